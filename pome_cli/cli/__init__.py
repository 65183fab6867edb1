"""The Typer command line: `pome run`, `pome eval`, `pome presets`, `pome config`,
`pome sweep`, `pome report`.

The top layer: it parses arguments, sets the process-wide runtime state
(`pome_cli.runs.runtime`), calls into the layers below and turns a `UserError` into one line
on stderr and a non-zero exit. Nothing imports it.
"""
