"""Subcommands of ``sarp``; one module each (see sarpdsl.cli)."""
