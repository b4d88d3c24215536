"""The `dexmpc` command line (see dexmpc.cli.main)."""

PROG = "dexmpc"  # the program name in usage, error and progress lines
