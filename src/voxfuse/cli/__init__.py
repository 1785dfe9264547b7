"""Command-line interface: one module per command, assembled in :mod:`voxfuse.cli.main`."""
