"""The ``ippc`` command line: ``cli.py`` (the parser, and the one place errors become ``ippc: error:`` lines) and one
module per group of subcommands, each with ``register(subparsers)``."""
