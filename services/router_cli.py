"""The parsers of ``spbtrack router``, ``check`` and ``schemas``; their handlers live in ``services.router``.

Kept apart so that ``spbtrack router --help`` builds its parser without importing Zenoh, numpy or pydantic.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _cmd_router(args: argparse.Namespace) -> int:
    from services.router import cmd_router

    return cmd_router(args)


def _cmd_check(args: argparse.Namespace) -> int:
    from services.router import cmd_check

    return cmd_check(args)


def _cmd_schemas(args: argparse.Namespace) -> int:
    from services.router import cmd_schemas

    return cmd_schemas(args)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``router``, ``check`` and ``schemas``."""
    p = subparsers.add_parser("router", help="run a Zenoh router in this process (the embedded default)")
    p.add_argument("--config", type=Path, help="router config YAML (see deploy/config/router.yaml)")
    p.add_argument("--listen", nargs="+", help="endpoints to listen on, e.g. tcp/127.0.0.1:7447")
    p.add_argument("--connect", nargs="+", help="other routers to link with")
    p.set_defaults(func=_cmd_router)
    c = subparsers.add_parser("check", help="check an installation: a round trip of messages through a router")
    c.add_argument("--endpoint", help="use this running router instead of starting one")
    c.add_argument("--frames", type=int, default=20, help="PointFrames to send (115k points each)")
    c.set_defaults(func=_cmd_check)
    s = subparsers.add_parser("schemas", help="write the JSON Schemas of the messages and configs")
    s.add_argument("--out", type=Path, default=Path("docs/schemas"), help="output folder")
    s.set_defaults(func=_cmd_schemas)
