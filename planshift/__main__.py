"""``python -m planshift``."""
from planshift.cli.main import main

raise SystemExit(main())
