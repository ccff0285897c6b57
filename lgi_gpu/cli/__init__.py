"""The ``lgi`` command line: every subcommand, its arguments and their defaults."""
