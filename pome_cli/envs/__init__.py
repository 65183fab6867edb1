"""The environments a run trains on: env ids, vector-env construction and the wrappers that
turn raw games into learning signals.

`factory` resolves an `EnvConfig` into a Gymnasium vector env (Atari through ale-py's
`AtariVectorEnv`, MinAtar, MiniGrid, classic control) and `env_wrappers` holds the vector
wrappers the learner needs on top (Atari life-loss terminals, forced FIRE steps, raw-score episode
statistics). `stack` is the learner's env stack over them (raw envs → `normalization` → the
POME wrapper), which owns the start of a run's rollouts, the end of each, and their state in
a checkpoint (with `env_state`, the games in progress as plain data). `minigrid_planes` is
MiniGrid's index grid as binary planes. May import
`pome_cli.runs` and `wrappers`; never the learner, the experiments or the CLI.
"""
