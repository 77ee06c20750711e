"""``python -m planshift.cli``."""
from planshift.cli.main import main

raise SystemExit(main())
