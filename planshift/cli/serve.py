"""``planshift serve``: the HTTP service (FastAPI under uvicorn); see service/."""
from __future__ import annotations


def register(sub) -> None:
    p = sub.add_parser("serve", help="run the HTTP service")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--data-dir", default=None, help="default: $PLANSHIFT_DATA_DIR or ./planshift-data")
    p.set_defaults(func=_serve)


def _serve(args) -> int:
    from service.main import serve

    serve(args.host, args.port, args.data_dir)
    return 0
