"""One module per ``mocha`` subcommand (see ``mocha_mvs.cli``)."""
