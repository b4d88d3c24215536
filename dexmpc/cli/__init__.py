"""The `dexmpc` command line (see dexmpc.cli.main)."""

PROG = "dexmpc"  # the program name in usage, error and progress lines

# exit codes of every subcommand (the README's table)
EXIT_FAILED = 1  # a run that failed: a diverging plant, a failed eval episode, no usable provider answer
EXIT_USAGE = 2  # bad input, one line `dexmpc: error: ...`, before anything runs
EXIT_INTERRUPTED = 130  # Ctrl-C, after writing what ran
EXIT_TERMINATED = 143  # 128 + SIGTERM
