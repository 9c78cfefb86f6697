"""One module per `hwysim` subcommand: register(subparsers) adds its parser and sets `run`."""
