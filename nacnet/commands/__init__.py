"""Subcommands of the ``nacnet`` command line (see :mod:`nacnet.cli`)."""
