"""``python -m service --host 0.0.0.0 --port 8000 --data-dir /data`` (what the container runs)."""
from __future__ import annotations

import argparse
import os

import sys

from service.core import StartupError
from service.main import serve


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="python -m service", description="Run the planshift HTTP service.")
    p.add_argument("--host", default=os.environ.get("PLANSHIFT_HOST", "127.0.0.1"))
    p.add_argument("--port", type=int, default=int(os.environ.get("PLANSHIFT_PORT", "8000")))
    p.add_argument("--data-dir", default=None, help="default: $PLANSHIFT_DATA_DIR or ./planshift-data")
    a = p.parse_args(argv)
    try:
        serve(a.host, a.port, a.data_dir)
    except StartupError as exc:
        sys.stderr.write(f"planshift: {exc}\n")
        raise SystemExit(2) from None


if __name__ == "__main__":
    main()
