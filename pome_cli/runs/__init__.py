"""The run machinery: what one training run is and what it leaves on disk.

The typed config (the package `config`, whose `__init__` is its public face; its modules:
the choices `allowed`, the schema and its checks `schema`, its keys `keys`, presets and files
`sources`, output `output`, overrides and resolution `resolution`, diffs `diff`); the layout
of a run directory and of a sweep's tree of them (`layout`); creating, finding and reading
run directories (`run_dir`, `run_state`); the code and machine each start of a run ran on
(`provenance`); atomic checkpoints (`checkpoint`); the metrics record and log (`metrics`,
`run_logger`); the terminal progress display (`progress`); number formatting (`formatting`);
process-wide runtime settings (`runtime`); the user-facing error type (`errors`) and "did you
mean" (`suggest`). This is the bottom layer of `pome_cli`: it imports
nothing else from `pome_cli`, so every layer above may use it. From `wrappers` (which never
imports `pome_cli`) it takes only the constants that define the config's choices
(`wrappers.choices`, which imports no torch), such as `TARGETS` for `pome.target`.
"""
