"""The preset YAMLs of ``pome run``, installed as the package data ``pome_cli.presets``."""
