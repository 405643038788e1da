"""One module per paper experiment, each behind a `gamp-drake` subcommand."""
