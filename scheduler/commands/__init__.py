"""One module per ``selfcam`` subcommand. Each exposes ``NAME``, ``HELP``,
``add_arguments(parser)`` and ``run(args) -> int``."""
