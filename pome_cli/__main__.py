"""``python -m pome_cli`` = the ``pome`` command."""

from __future__ import annotations

from pome_cli.cli.app import main

if __name__ == "__main__":
    main()
