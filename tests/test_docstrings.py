"""The public functions of the torch modules (geometry, losses, nets, metrics) state their tensor
shapes and dtypes in Args / Returns sections (kornia's style), and their examples run."""
import ast
import doctest
import importlib
import re

import pytest

from softennet.fingerprint import PACKAGE_ROOT

# nets/pac_cpu.py (the fused kernel's build and binding) is reworked separately and left out here
TORCH_MODULES = sorted(
    [p for p in (PACKAGE_ROOT / "geometry").glob("*.py")]
    + [p for p in (PACKAGE_ROOT / "nets").glob("*.py") if p.name != "pac_cpu.py"]
    + [PACKAGE_ROOT / "losses.py", PACKAGE_ROOT / "evaluation" / "metrics.py"])
# public functions that take and give no tensor (Python numbers and dicts): Args / Returns, no shape
NO_TENSOR = {"geometry/cameras.py:fov_focal", "evaluation/metrics.py:frame_table_rows",
             "evaluation/metrics.py:format_metrics"}
# a shape in parentheses: () for a scalar, or one naming B, N, C, H, W, ..., or a number and a comma
SHAPE = re.compile(r"\((?:\)|[^()]*(?:\b[BNCHW]\b|\.\.\.|\d+,)[^()]*\))")
DTYPE = re.compile(r"\b(float\w*|int\w*|bool|uint8|dtype|bfloat16)\b")


def _module_name(path):
    return "softennet." + path.relative_to(PACKAGE_ROOT).with_suffix("").as_posix().replace("/", ".")


def _public_functions(path):
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return [(node.name, ast.get_docstring(node) or "") for node in tree.body
            if isinstance(node, ast.FunctionDef) and not node.name.startswith("_")]


def test_the_modules_are_found():
    names = {p.relative_to(PACKAGE_ROOT).as_posix() for p in TORCH_MODULES}
    assert {"geometry/cameras.py", "geometry/warp.py", "losses.py", "evaluation/metrics.py", "nets/pac.py"} <= names
    assert sum(len(_public_functions(p)) for p in TORCH_MODULES) > 40


@pytest.mark.parametrize("path", TORCH_MODULES, ids=lambda p: p.relative_to(PACKAGE_ROOT).as_posix())
def test_public_functions_state_shapes_and_dtypes(path):
    rel = path.relative_to(PACKAGE_ROOT).as_posix()
    problems = []
    for name, doc in _public_functions(path):
        if "Args:" not in doc or "Returns:" not in doc:
            problems.append(f"{name}: no Args: / Returns: section")
            continue
        sections = doc[min(doc.index("Args:"), doc.index("Returns:")):]
        if f"{rel}:{name}" in NO_TENSOR:
            continue
        if not SHAPE.search(sections):
            problems.append(f"{name}: Args / Returns name no shape such as (B, 3, H, W)")
        if not DTYPE.search(sections):
            problems.append(f"{name}: Args / Returns name no dtype (float, int64, bool, ...)")
    assert not problems, f"{rel}: {problems}"


def test_the_shape_check_can_fail():
    assert SHAPE.search("Returns:\n    (B, 1, H, W) float") and SHAPE.search("(6,) or (..., 3, 3)")
    assert SHAPE.search("() scalar") and not SHAPE.search("Returns:\n    the depth (cm), see (below)")


@pytest.mark.parametrize("path", TORCH_MODULES, ids=lambda p: p.relative_to(PACKAGE_ROOT).as_posix())
def test_docstring_examples_run(path):
    module = importlib.import_module(_module_name(path))
    result = doctest.testmod(module, optionflags=doctest.NORMALIZE_WHITESPACE, report=False)
    assert result.failed == 0, f"{path.name}: {result.failed} of {result.attempted} examples failed (python -m doctest -v)"


def test_examples_exist_where_they_are_cheap():
    """Every public function of geometry and losses has an ``Example:`` but the few that need a
    configuration or a whole batch."""
    needs_more = {"depth_scale_terms", "compute_losses", "build_weighting", "combine_tasks"}
    missing = [f"{p.name}:{name}" for p in TORCH_MODULES if p.parent.name == "geometry" or p.name == "losses.py"
               for name, doc in _public_functions(p) if "Example:" not in doc and name not in needs_more]
    assert not missing, missing
