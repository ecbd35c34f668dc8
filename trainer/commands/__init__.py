"""One module per `trainer` subcommand."""
