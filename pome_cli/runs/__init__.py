"""The run machinery: what one training run is and what it leaves on disk.

The typed config (`config`, the public face of its parts: the schema `config_schema`, its
keys `config_fields`, the choices and checks `config_validation`, presets and files
`config_sources`, overrides and resolution `config_resolve`, output `config_output`, diffs
`config_diff`); the layout of a run directory and of a
sweep's tree of them (`layout`); creating, finding and reading run directories (`run_dir`,
`run_state`); atomic checkpoints (`checkpoint`); the metrics record and log (`metrics`,
`run_logger`); the terminal progress display (`progress`); number formatting
(`formatting`); process-wide runtime settings (`runtime`); the user-facing error type
(`errors`) and "did you mean" (`suggest`). This is the bottom layer of `pome_cli`: it imports
nothing else from `pome_cli`, so every layer above may use it. From `wrappers` (which never
imports `pome_cli`) it takes only the constants that define the config's choices
(`wrappers.choices`, which imports no torch), such as `TARGETS` for `pome.target`.
"""
