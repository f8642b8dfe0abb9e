"""`python -m robograft ...`: the `robograft` command."""
from robograft.cli import main

raise SystemExit(main())
