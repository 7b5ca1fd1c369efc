"""Shared pytest fixtures: the toy configuration, sweep and trained run, hand-made run folders and
data sets."""
import copy
import math
from pathlib import Path
from typing import NamedTuple

import pytest
import torch
import yaml

REPO = Path(__file__).resolve().parents[1]

# The files that take minutes run first, slowest first: under pytest-xdist (tox: one worker per CPU,
# a file per worker) they then start at once on separate workers, instead of one worker being left
# alone with a long file at the end while the others idle.
SLOW_FILES_FIRST = ("test_bench_sweep.py", "test_sweep_stale.py", "test_bench_train.py",
                    "test_bench_inference.py", "test_benchmarks.py")


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return SLOW_FILES_FIRST.index(name) if name in SLOW_FILES_FIRST else len(SLOW_FILES_FIRST)

    items.sort(key=rank)  # stable: every file keeps its tests' order


def sweep_base(name: str = "smoke") -> dict:
    """The ``base`` of ``sweeps/<name>.yaml`` (a fresh dict). The smoke sweep's is the toy
    configuration: a 32 px pinhole phantom (3 sequences of 12 frames), one epoch of 2 steps of
    batch 2, 4 evaluation frames, on the CPU."""
    return yaml.safe_load((REPO / "sweeps" / f"{name}.yaml").read_text())["base"]


@pytest.fixture(scope="session")
def phantom_cache(tmp_path_factory):
    """One phantom cache for the session (rendered on first use, keyed by the phantom's options):
    ``data.cache_dir`` of :func:`tiny_config`, and ``$SOFTENNET_CACHE`` where a test sets it."""
    return tmp_path_factory.mktemp("phantom-cache")


@pytest.fixture(scope="session")
def tiny_config(phantom_cache):
    """``tiny_config(base_from="smoke", **overrides) -> Config``: the toy configuration (the base of
    ``sweeps/<base_from>.yaml``, its phantom cached in :func:`phantom_cache`) with dotted-key
    overrides, applied in order: ``tiny_config(**{"train.epochs": 2, "data.phantom.seed": 3})``.
    ``base_from="smoke_pseudo"``: the pseudo-label recipe's (a 150 deg double-sphere phantom, labels hidden)."""
    from softennet.config import load_config

    def make(base_from="smoke", **overrides):
        return load_config(sweep_base(base_from), {"data.cache_dir": str(phantom_cache), **overrides})

    return make


def _non_negative_numbers(obj):
    if isinstance(obj, bool):
        return
    if isinstance(obj, (int, float)):
        assert math.isfinite(obj) and obj >= 0, obj
    elif isinstance(obj, dict):
        for v in obj.values():
            _non_negative_numbers(v)
    elif isinstance(obj, list):
        for v in obj:
            _non_negative_numbers(v)


@pytest.fixture
def quick_benchmarks(tmp_path):
    """``quick_benchmarks(*names) -> results.json as a dict``: the named benchmarks in quick mode
    through the one runner (``python -m benchmarks --quick --only ...``), into ``tmp_path``. Fails
    unless every one of them ran without error, wrote its Markdown section, and reported only finite,
    non-negative numbers."""
    import json

    from benchmarks.__main__ import main

    def run(*names):
        rc = main(["--quick", "--only", *names, "--out", str(tmp_path)])
        results = json.loads((tmp_path / "results.json").read_text())
        failed = {n: r["error"].splitlines()[-1] for n, r in results["benchmarks"].items() if "error" in r}
        assert rc == 0 and not failed, failed
        assert set(results["benchmarks"]) == set(names)
        md = (tmp_path / "results.md").read_text()
        for name in names:
            assert f"## {name}" in md
        _non_negative_numbers(results["benchmarks"])
        return results

    return run


class TinyRun(NamedTuple):
    config: object  # softennet.config.Config
    run_dir: Path
    metrics: dict  # what train() returned (a copy per call)


@pytest.fixture(scope="session")
def tiny_run(tiny_config, tmp_path_factory):
    """``tiny_run(**kwargs) -> TinyRun``: a finished run of ``tiny_config(**kwargs)``, trained
    on first use and shared by every later call with the same configuration in the session. Read
    its folder only (a test that changes it copies it first)."""
    from softennet.config import config_hash, dump_yaml
    from softennet.training.train import train

    root = tmp_path_factory.mktemp("tiny-runs")
    runs = {}

    def get(**kwargs):
        cfg = tiny_config(**kwargs)
        key = dump_yaml(cfg)  # every key, also those a run id leaves out (logging, checkpoints)
        if key not in runs:
            run_dir = root / f"{config_hash(cfg)}-{len(runs)}"
            runs[key] = TinyRun(cfg, run_dir, train(cfg, run_dir, progress=False))
        run = runs[key]
        return run._replace(metrics=copy.deepcopy(run.metrics))

    return get


@pytest.fixture(scope="session")
def tiny_sweep():
    """``tiny_sweep(folder, variants, name="tiny", base_from="smoke", base_overrides=None, retries=0,
    **fields) -> Path``: writes ``folder/<name>.yaml``, a sweep of ``variants`` on the base of
    ``sweeps/<base_from>.yaml`` (the smoke sweep's: the toy configuration) with dotted-key
    ``base_overrides`` applied, and ``fields`` (seeds, store, select, report, ...) at its top level."""
    from softennet.config import apply_overrides

    def write(folder, variants, name="tiny", base_from="smoke", base_overrides=None, retries=0, **fields):
        base = apply_overrides(sweep_base(base_from), base_overrides)
        path = Path(folder) / f"{name}.yaml"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump({"name": name, "base": base, "variants": variants, "retries": retries,
                                        **fields}))
        return path

    return write


@pytest.fixture
def float64():
    """Run a test in float64 (round trips checked to 1e-9), restoring the default dtype after."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def _write_checkpoint(run_dir, cfg, model, which="best", epochs_completed=1, global_step=1):
    """A run directory as the trainer leaves it: ``config.yaml`` and ``checkpoints/<which>.pt`` with
    ``model``'s weights (and an initial task weighting where ``cfg`` has one)."""
    from softennet.checkpoint import CheckpointMeta, checkpoint_path, save_checkpoint
    from softennet.config import config_hash, dump_yaml
    from softennet.losses import build_weighting

    run_dir = Path(run_dir)
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text(dump_yaml(cfg))
    weighting = build_weighting(cfg.loss, cfg.model.tasks)
    meta = CheckpointMeta(epochs_completed=epochs_completed, global_step=global_step, best_value=None,
                          best_epoch=epochs_completed - 1, config_hash=config_hash(cfg), camera_model="pinhole",
                          complete=which == "last")
    save_checkpoint(checkpoint_path(run_dir, which), meta, model.state_dict(),
                    weighting.state_dict() if weighting is not None else None)
    return meta


@pytest.fixture(scope="session")
def write_checkpoint():
    """``write_checkpoint(run_dir, cfg, model, which="best", epochs_completed=1, global_step=1)``:
    a run directory with config.yaml and one checkpoint written through softennet.checkpoint."""
    return _write_checkpoint


def _write_frames(run_dir, metrics, seed=0, n_frames=6, sequence="S1"):
    """``run_dir/metrics_frames.csv`` (as the trainer writes it) whose table values are ``metrics``:
    each depth metric the mean of its frames' values (spread around it, differently per ``seed``),
    ``lumen_iou`` (up to 3 decimals) from the frames' summed confusion counts. Returns the path."""
    import csv

    import numpy as np

    from softennet.metric_registry import LUMEN_COUNTS, frame_columns

    rng = np.random.default_rng(seed)
    rows = [{"sequence": sequence, "index": i} for i in range(n_frames)]
    offsets = np.linspace(-1.0, 1.0, n_frames)  # sums to 0: the mean stays the value
    for name in (n for n in frame_columns("depth") if n in metrics):
        value = float(metrics[name])
        spread = 0.2 * (min(value, 1 - value) if 0 < value < 1 else abs(value))
        for row, e in zip(rows, rng.permutation(offsets)):
            row[name] = repr(value + spread * float(e))
    if "lumen_iou" in metrics:
        total = 6000
        tp = round(float(metrics["lumen_iou"]) * total)
        weights = rng.permutation(np.arange(1, n_frames + 1))

        def split(count):
            parts = [int(count * w) // int(weights.sum()) for w in weights]
            parts[0] += count - sum(parts)
            return parts

        counts = dict(zip(LUMEN_COUNTS[:3], (split(tp), split((total - tp) // 2), split(total - tp - (total - tp) // 2))))
        counts[LUMEN_COUNTS[3]] = [2000 - sum(c[i] for c in counts.values()) for i in range(n_frames)]
        for i, row in enumerate(rows):
            row.update({name: counts[name][i] for name in LUMEN_COUNTS})
    path = Path(run_dir) / "metrics_frames.csv"
    names = list(dict.fromkeys(k for row in rows for k in row))
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=names)
        writer.writeheader()
        writer.writerows(rows)
    return path


@pytest.fixture(scope="session")
def write_frames():
    """``write_frames(run_dir, metrics, seed=0, n_frames=6)``: a ``metrics_frames.csv`` whose table
    values (depth: mean over frames; lumen_iou: from summed counts) are ``metrics``."""
    return _write_frames


def _write_png_oiio(path, array):
    """An 8- or 16-bit PNG written with OpenImageIO directly (not through the package's writers)."""
    import numpy as np
    import OpenImageIO as oiio

    array = np.ascontiguousarray(array if array.ndim == 3 else array[..., None])
    h, w, c = array.shape
    out = oiio.ImageOutput.create(str(path))
    out.open(str(path), oiio.ImageSpec(w, h, c, oiio.UINT8 if array.dtype == np.uint8 else oiio.UINT16))
    out.write_image(array)
    out.close()


def _make_simcol3d(root, sequences=("S1", "S2"), frames=6, height=40, width=48):
    """A small data set in SimCol3D's layout that no code of this package rendered: per sequence a
    folder ``Frames_<name>`` of ``FrameBuffer_NNNN.png`` (8-bit RGB) and ``Depth_NNNN.png`` (16-bit,
    ``round(z / 20 * 65280)``), ``SavedPosition_<name>.txt`` / ``SavedRotationQuaternion_<name>.txt``
    (the camera moves 0.2 cm along +z per frame, no rotation) beside them, and one ``cam.txt``.

    The scene is drawn by hand: a tunnel whose far end (the lumen) sits off the image centre and
    moves a little from frame to frame; depth rises from 1.5 cm at the wall to 12 cm there, the
    brightness falls with depth (inverse square) and a ring texture follows the depth."""
    import numpy as np

    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    fx = width / 2.0
    (root / "cam.txt").write_text(f"{fx} 0 {(width - 1) / 2}\n0 {fx} {(height - 1) / 2}\n0 0 1\n")
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    for k, name in enumerate(sequences):
        folder = root / f"Frames_{name}"
        folder.mkdir(exist_ok=True)
        for i in range(frames):
            cu, cv = width * (0.62 - 0.1 * k) + i, height * 0.4 + 0.5 * i
            r = np.hypot(u - cu, v - cv) / (0.45 * width)
            z = 1.5 + 10.5 * np.clip(1.0 - r, 0.0, 1.0) ** 2
            shade = np.clip(4.0 / z ** 2, 0, 1) * (0.75 + 0.25 * np.sin(6.0 * z + 0.7 * k))
            rgb = np.stack([shade, 0.55 * shade, 0.45 * shade], -1)
            _write_png_oiio(folder / f"FrameBuffer_{i:04d}.png", np.round(rgb * 255).astype(np.uint8))
            _write_png_oiio(folder / f"Depth_{i:04d}.png", np.round(z / 20 * 65280).astype(np.uint16))
        (root / f"SavedPosition_{name}.txt").write_text("".join(f"0 0 {0.2 * i:.3f}\n" for i in range(frames)))
        (root / f"SavedRotationQuaternion_{name}.txt").write_text("0 0 0 1\n" * frames)
    return root


@pytest.fixture(scope="session")
def simcol3d_root(tmp_path_factory):
    """A hand-made SimCol3D-layout folder (two sequences S1, S2 of 6 frames, 40x48 px)."""
    return _make_simcol3d(tmp_path_factory.mktemp("simcol3d") / "SyntheticColon_I")
