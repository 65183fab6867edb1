"""Experiments made of many runs: the sweep that launches `pome run` for every
(preset, env, seed) cell, and the report that reads their run directories back.

Runs are reached only as subprocesses and run directories, through `pome_cli.runs`; this
layer never imports the learner. May import `pome_cli.runs` (and `pome_cli.envs` for game
lists); never the CLI.
"""
