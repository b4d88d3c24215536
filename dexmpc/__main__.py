"""`python -m dexmpc` is the `dexmpc` command."""

from dexmpc.cli.main import main

raise SystemExit(main())
