"""The `unloc` command line: argument parsing, one module per subcommand."""
