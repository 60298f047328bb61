"""The ``dbstereo`` console script: the network's subcommands (dbstereo.cli) plus ``serve``.

It lives on the service side because the service depends on the runtime half of ``dbstereo``,
never the other way round; ``dbstereo serve`` in the torch-free image needs nothing else."""

from __future__ import annotations

import argparse

from dbstereo.cli import build_parser
from dbstereo.cli import main as network_main


def _cmd_serve(args: argparse.Namespace) -> int:
    from .server import serve

    return serve(host=args.host, port=args.port, model_store=args.model_store)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    q = sub.add_parser("serve", help="HTTP service (one uvicorn worker)")
    q.add_argument("--host")
    q.add_argument("--port", type=int)
    q.add_argument("--model-store", dest="model_store")
    q.set_defaults(func=_cmd_serve)
    return network_main(argv, parser)


if __name__ == "__main__":
    raise SystemExit(main())
