"""The `debris-twin` command line: one module per subcommand, argparse only."""
