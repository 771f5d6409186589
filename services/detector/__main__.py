"""``python -m services.detector detect ...``: the detector worker without the full ``spbtrack`` parser."""

from __future__ import annotations

import argparse
import sys

from services.detector.cli import register
from services.detector.eval_parser import register_eval


def main(argv: list[str] | None = None) -> int:
    """Parse ``detect`` / ``eval detector`` arguments and run the command."""
    parser = argparse.ArgumentParser(prog="python -m services.detector")
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    register(sub)
    eval_parser = sub.add_parser("eval", help="evaluations")
    register_eval(eval_parser.add_subparsers(dest="eval_command", metavar="<what>"))
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help(sys.stderr)
        return 2
    code: int = func(args)
    return code


if __name__ == "__main__":
    sys.exit(main())
