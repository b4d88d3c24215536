"""The `dexmpc` command line (see dexmpc.cli.main)."""
