"""The ``softennet`` command: parse, call, print.

Each subcommand lives in ``softennet/commands/<name>.py`` exposing ``register(subparsers)``; those
modules import nothing heavy at module level (``softennet predict`` must not import torch).
"""
from __future__ import annotations

import argparse
import importlib
import sys

from softennet.version import __version__

# every name here must be a module of softennet/commands/: a missing one is an error, never skipped,
# so a typo cannot silently hide a command (tests/test_cli.py imports each one)
COMMAND_MODULES = ("data", "train", "eval", "sweep", "runs", "report", "export", "predict", "reproduce")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="softennet",
        description="SoftEnNet ablation harness: render data, train variants, run sweeps, "
        "regenerate tables, export and run the winner.",
    )
    parser.add_argument("--version", action="version", version=f"softennet {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        command_module(name).register(sub)
    return parser


def command_module(name: str):
    """The module ``softennet.commands.<name>``; ImportError naming it when it is missing or has no
    ``register(subparsers)``."""
    modname = f"softennet.commands.{name}"
    try:
        module = importlib.import_module(modname)
    except ModuleNotFoundError as exc:
        if exc.name != modname:
            raise  # the command exists but one of its own imports is missing: keep that error
        raise ImportError(f"softennet command {name!r}: module {modname} does not exist "
                          "(listed in softennet.cli.COMMAND_MODULES)", name=modname) from None
    if not callable(getattr(module, "register", None)):
        raise ImportError(f"softennet command {name!r}: {modname} has no register(subparsers) function",
                          name=modname)
    return module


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
