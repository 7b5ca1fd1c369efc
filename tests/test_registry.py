"""The extension points' names live in softennet/registry.py: every layer reads them from there, a
name registered there alone is accepted everywhere, and no layer spells one the registry lacks."""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from softennet.config import ConfigError, validate
from softennet.registry import (CAMERAS, DATASETS, EXECUTORS, NO_PATHWAY, PATHWAYS, REGISTRIES, Registry,
                                RegistryError, load_target, pathway_kinds)

PACKAGE = Path(__file__).resolve().parent.parent / "softennet"
# which registry the names compared with, or passed as, a variable of this name come from
NAMED_BY = {"dataset": DATASETS, "layout": DATASETS, "executor": EXECUTORS, "camera": CAMERAS,
            "camera_model": CAMERAS, "model": CAMERAS, "pathway": None, "pathway_kind": None}


def _names_of(registry) -> tuple[str, ...]:
    return pathway_kinds() if registry is None else registry.names()


def test_registry_lookups_and_errors():
    reg = Registry("widget", facts={"size": 1})
    reg.register("a", "softennet.registry:Registry")
    reg.register("b", "softennet.registry:Registry", size=2)
    assert reg.names() == ("a", "b") and "a" in reg and "c" not in reg
    assert reg.get("b").fact("size") == 2 and reg.get("a").fact("size") == 1 and reg.with_fact("size", 2) == ("b",)
    assert reg.load("a") is Registry
    with pytest.raises(RegistryError, match=r"--widget: unknown widget 'c': expected one of a, b"):
        reg.get("c", "--widget")
    with pytest.raises(ValueError, match="'a' is registered already"):
        reg.register("a", "x:y")
    with pytest.raises(ValueError, match="unknown facts \\['colour'\\]"):
        reg.register("c", "x:y", colour="red")
    with pytest.raises(ValueError, match="target must be 'module:attribute'"):
        reg.register("c", "softennet.registry")
    reg.unregister("b")
    assert reg.names() == ("a",)


def test_every_registered_implementation_exists_and_matches_its_module():
    from softennet.geometry.cameras import DOUBLE_SPHERE, PINHOLE
    from softennet.nets.pathways import SimplePathwayLayer, TFGLayer
    from softennet.sweep.executors import make_executor

    for registry in REGISTRIES.values():
        for entry in registry:
            assert entry.load() is not None, entry
            if entry.facts.get("detect"):
                assert callable(load_target(entry.facts["detect"])), entry
    from softennet.data.phantom.options import CAMERAS as PHANTOM_CAMERAS

    assert set(PHANTOM_CAMERAS) <= set(CAMERAS.names())
    assert PATHWAYS.load("pac") is TFGLayer and PATHWAYS.load("conv") is SimplePathwayLayer
    assert CAMERAS.load("pinhole") is PINHOLE and CAMERAS.load("double_sphere") is DOUBLE_SPHERE
    assert make_executor("inline").name == "inline"
    assert NO_PATHWAY not in PATHWAYS


def test_importing_the_names_does_not_import_torch():
    code = ("import sys; import softennet.registry, softennet.config, softennet.sweep.spec, softennet.commands.data, "
            "softennet.commands.sweep, softennet.report.provenance, softennet.sweep.datacheck; "
            "print('torch' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=PACKAGE.parent)
    assert out.stdout.strip() == "False"


@pytest.fixture
def extra_dataset():
    """A dataset registered in the registry alone: SimCol3D's reader under a new name."""
    name = "colon_extra"
    DATASETS.register(name, "softennet.data.readers:read_simcol3d", title="Colon extra",
                      description="the SimCol3D reader under another name")
    yield name
    DATASETS.unregister(name)


def test_a_dataset_added_to_the_registry_alone_is_accepted_everywhere(extra_dataset, simcol3d_root, tmp_path,
                                                                      tiny_sweep, capsys):
    from softennet.cli import main
    from softennet.data.pairs import load_sequences
    from softennet.report.provenance import describe_data
    from softennet.sweep.spec import load_sweep

    data = {"dataset": extra_dataset, "root": str(simcol3d_root), "height": 32, "width": 32}
    cfg = validate({"data": data})  # config validation
    assert cfg.data.dataset == extra_dataset
    seqs, layout, _, _ = load_sequences(cfg.data)  # the data layer reads it with the registered reader
    assert layout == extra_dataset and [s.name for s in seqs] == ["S1", "S2"]
    assert describe_data(cfg.data) == ("Colon extra", "the SimCol3D reader under another name; 32x32 px input")
    path = tiny_sweep(tmp_path, [{"label": "a"}], base_overrides={"data.dataset": extra_dataset,
                                                                   "data.root": str(simcol3d_root)},
                      eval_on=[{"dataset": extra_dataset, "root": str(simcol3d_root)}])
    spec = load_sweep(path)  # sweep validation (the base and eval_on)
    assert spec.variants[0].config.data.dataset == extra_dataset and spec.eval_on[0].dataset == extra_dataset
    assert main(["data", "info", str(simcol3d_root), "--layout", extra_dataset, "--json"]) == 0  # data info
    info = json.loads(capsys.readouterr().out)
    assert info["layout"] == extra_dataset and info["sequences"] == 2 and info["frames"] == 12
    DATASETS.unregister(extra_dataset)
    try:
        with pytest.raises(ConfigError, match=f"data.dataset: unknown dataset '{extra_dataset}': expected one of "
                                              "phantom, ucl2019, simcol3d, frames"):
            validate({"data": data})
        with pytest.raises(SystemExit):
            main(["data", "info", str(simcol3d_root), "--layout", extra_dataset])
        assert "invalid choice: 'colon_extra'" in capsys.readouterr().err
    finally:
        DATASETS.register(extra_dataset, "softennet.data.readers:read_simcol3d")


def test_config_sweep_and_cli_choices_are_the_registries():
    from softennet.cli import build_parser
    from softennet.config import CameraConfig, DataConfig, ModelConfig

    with pytest.raises(ValueError, match="unknown pathway kind 'pacc': expected one of none, conv, pac"):
        ModelConfig(pathway="pacc")
    with pytest.raises(ValueError, match="unknown camera model 'fisheye': expected one of pinhole, double_sphere"):
        CameraConfig(model="fisheye", fx=1, fy=1, cx=0, cy=0)
    with pytest.raises(ValueError, match="camera: only for dataset frames"):
        DataConfig(dataset="phantom", camera={"fx": 1, "fy": 1, "cx": 0, "cy": 0})
    parser = build_parser()
    subcommands = {a.dest: a for a in parser._actions if a.dest == "command"}["command"].choices

    def choices(command, *path, option):
        p = subcommands[command]
        for name in path:
            p = next(a for a in p._actions if a.dest.endswith("_command")).choices[name]
        return tuple(next(a for a in p._actions if option in a.option_strings).choices)

    assert choices("sweep", "run", option="--executor") == EXECUTORS.names()
    assert choices("reproduce", option="--executor") == EXECUTORS.names()
    assert choices("data", "info", option="--layout") == DATASETS.names()
    assert choices("data", "phantom", option="--camera") == CAMERAS.names()


def _string_constants(node) -> list[str]:
    return [n.value for n in ast.walk(node) if isinstance(n, ast.Constant) and isinstance(n.value, str)]


def _variable_name(node) -> str | None:
    if isinstance(node, ast.Attribute):
        return node.attr
    if isinstance(node, ast.Name):
        return node.id
    return None


def extension_name_uses(tree: ast.AST):
    """(line, variable, literal) for every string literal compared with (``==``, ``!=``, ``in``), or
    given as the value or default of, a variable named in :data:`NAMED_BY`."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Compare) and all(isinstance(op, (ast.Eq, ast.NotEq, ast.In, ast.NotIn))
                                                 for op in node.ops):
            sides = [node.left, *node.comparators]
            names = [_variable_name(s) for s in sides if _variable_name(s) in NAMED_BY]
            for side in sides:
                if names and isinstance(side, (ast.Constant, ast.Tuple, ast.List, ast.Set)):
                    for literal in _string_constants(side):
                        yield node.lineno, names[0], literal
        elif isinstance(node, ast.keyword) and node.arg in NAMED_BY and isinstance(node.value, ast.Constant):
            if isinstance(node.value.value, str):
                yield node.value.lineno, node.arg, node.value.value
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = node.args.args + node.args.kwonlyargs
            defaults = [None] * (len(node.args.args) - len(node.args.defaults)) + node.args.defaults + \
                node.args.kw_defaults
            for arg, default in zip(args, defaults):
                if arg.arg in NAMED_BY and isinstance(default, ast.Constant) and isinstance(default.value, str):
                    yield default.lineno, arg.arg, default.value
        elif isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name) and node.target.id in NAMED_BY:
            if isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
                yield node.lineno, node.target.id, node.value.value


def hard_coded_lists(tree: ast.AST):
    """(line, registry kind, names) for every tuple, list or set literal (a ``Literal[...]`` and a
    ``choices=`` included) holding two or more names of one registry: a list of an extension point's
    names written out instead of read from the registry."""
    for node in ast.walk(tree):
        if isinstance(node, (ast.Tuple, ast.List, ast.Set)):
            strings = [e.value for e in node.elts if isinstance(e, ast.Constant) and isinstance(e.value, str)]
            for kind, registry in REGISTRIES.items():
                known = [s for s in strings if s in _names_of(registry if kind != "pathways" else None)]
                if len(known) >= 2:
                    yield node.lineno, kind, known


def test_no_layer_names_an_extension_the_registries_lack_or_lists_their_names():
    unknown, lists, uses = [], [], 0
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE).as_posix()
        if rel == "registry.py":
            continue
        tree = ast.parse(path.read_text())
        for line, variable, literal in extension_name_uses(tree):
            uses += 1
            if literal not in _names_of(NAMED_BY[variable]) and not (variable == "model" and literal in ("", "?")):
                unknown.append(f"{rel}:{line}: {variable} {literal!r}")
        lists += [f"{rel}:{line}: {kind} {names}" for line, kind, names in hard_coded_lists(tree)]
    assert uses > 15  # the layers do name extensions (the phantom, pinhole defaults, ...): the scan sees them
    assert not unknown, "names no registry holds (register them in softennet/registry.py):\n  " + "\n  ".join(unknown)
    assert not lists, "lists of registered names written out (read them from softennet/registry.py):\n  " + \
        "\n  ".join(lists)


def test_the_name_checks_catch_an_unregistered_name_and_a_written_out_list():
    tree = ast.parse("def f(layout='nope'):\n    if cfg.dataset == 'ucl2019' or camera in ('pinhole', 'fish'):\n"
                     "        pass\nchoices = ('inline', 'local')\n")
    uses = sorted(extension_name_uses(tree))
    assert uses == [(1, "layout", "nope"), (2, "camera", "fish"), (2, "camera", "pinhole"), (2, "dataset", "ucl2019")]
    assert list(hard_coded_lists(tree)) == [(4, "executors", ["inline", "local"])]
