"""Subcommands of the `cnos` CLI, each a thin layer over the library."""
