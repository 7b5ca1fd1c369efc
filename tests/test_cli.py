"""The ``softennet`` command table: every listed command imports and answers ``--help``; a listed
command without a module is an error, not a silently missing subcommand."""
from __future__ import annotations

import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import softennet.commands
from softennet import cli

REPO = Path(__file__).resolve().parents[1]


def test_every_command_module_is_listed_and_every_listed_one_exists():
    on_disk = {m.name for m in pkgutil.iter_modules(softennet.commands.__path__)}
    assert set(cli.COMMAND_MODULES) == on_disk
    assert len(set(cli.COMMAND_MODULES)) == len(cli.COMMAND_MODULES)


@pytest.mark.parametrize("name", cli.COMMAND_MODULES)
def test_each_command_imports_and_prints_its_help(name, capsys):
    module = cli.command_module(name)
    assert callable(module.register)
    with pytest.raises(SystemExit) as exit_info:
        cli.main([name, "--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: softennet {name}")


def test_top_level_help_lists_every_command():
    # a fresh process: the real entry point, with nothing imported beforehand
    proc = subprocess.run([sys.executable, "-m", "softennet.cli", "--help"], cwd=REPO, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for name in cli.COMMAND_MODULES:
        assert f"    {name} " in proc.stdout or f"    {name}\n" in proc.stdout, name


def test_a_listed_command_without_a_module_fails_loudly(monkeypatch):
    monkeypatch.setattr(cli, "COMMAND_MODULES", (*cli.COMMAND_MODULES, "bench"))
    with pytest.raises(ImportError, match=r"softennet command 'bench': module softennet\.commands\.bench "
                                          r"does not exist"):
        cli.build_parser()


def test_a_command_module_without_register_fails_loudly(monkeypatch):
    monkeypatch.setattr(cli, "COMMAND_MODULES", ("data", "__init__"))
    with pytest.raises(ImportError, match=r"has no register\(subparsers\) function"):
        cli.build_parser()
