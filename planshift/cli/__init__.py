"""The ``planshift`` command line (one subcommand per job; JSON on stdout, exit 2 on bad input)."""
from planshift.cli.main import main

__all__ = ["main"]
