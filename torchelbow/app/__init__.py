"""The command-line application: ``torchelbow`` subcommands, output files and figures (top layer)."""
