"""The ``softennet`` command: parse, call, print.

Each subcommand lives in ``softennet/commands/<name>.py`` exposing ``register(subparsers)``; those
modules import nothing heavy at module level (``softennet predict`` must not import torch).
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import sys

from softennet import __version__

COMMAND_MODULES = ("data", "train", "eval", "sweep", "report", "export", "predict", "bench", "reproduce")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="softennet",
        description="SoftEnNet ablation harness: render data, train variants, run sweeps, "
        "regenerate tables, export and run the winner.",
    )
    parser.add_argument("--version", action="version", version=f"softennet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        modname = f"softennet.commands.{name}"
        if importlib.util.find_spec(modname) is None:
            continue
        importlib.import_module(modname).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        rc = args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # user-facing errors carry their own message
        from softennet.errors import UserError

        if isinstance(exc, UserError):
            print(f"error: {exc}", file=sys.stderr)
            return 2
        raise
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
