"""The pseudo-label recipe end to end at toy size: ``sweeps/smoke_pseudo.yaml`` (a 150 deg double-sphere
phantom with an off-centre principal point, labels hidden) trains the depth baseline first, then
SoftEnNet on its pseudo-labels, beside SoftEnNet on the true labels, with no failed or blocked run;
a rerun trains nothing and recomputes no label; a run is evaluated on a hand-made SimCol3D set; the
report has the pseudo-label table; ``softennet predict`` runs on the twin's double-sphere video."""
from __future__ import annotations

import csv
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from softennet.data import labels as L
from softennet.sweep.spec import load_sweep
from softennet.sweep.store import RunStore

REPO = Path(__file__).resolve().parents[1]
SPEC = REPO / "sweeps" / "smoke_pseudo.yaml"

pytestmark = pytest.mark.slow


def cli(args, env, timeout=600) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "softennet.cli", *map(str, args)], env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.fixture(scope="module")
def pipeline(tmp_path_factory, phantom_cache):
    root = tmp_path_factory.mktemp("pipeline")
    env = {**os.environ, "SOFTENNET_CACHE": str(phantom_cache), "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    store = root / "runs"
    t0 = time.perf_counter()
    proc = cli(["sweep", "run", SPEC, "--store", store, "--workers", "2", "--quiet", "--json"], env)
    wall = time.perf_counter() - t0
    print(f"smoke_pseudo: {wall:.1f} s with 2 local workers")
    spec = load_sweep(SPEC)
    ids = {v.label: v.id for v in spec.variants}
    return {"root": root, "env": env, "store": RunStore(store), "proc": proc, "ids": ids, "spec": spec}


def test_the_recipe_runs_with_no_failed_or_blocked_run(pipeline):
    proc, ids, store = pipeline["proc"], pipeline["ids"], pipeline["store"]
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary["failed"] == {} and summary["blocked"] == {} and sorted(summary["trained"]) == sorted(ids.values())
    depth, soft = store.read_status(ids["baseline_depth"]), store.read_status(ids["softennet_pseudo"])
    assert soft.history[0].started >= depth.history[-1].finished  # listed first, trained after its dependency
    lumen = yaml_config(store, ids["softennet_pseudo"])["data"]["lumen_labels"]
    assert lumen["run"] == ids["baseline_depth"] and lumen["from"] == "baseline_depth"
    assert lumen["run_dir"] == str(store.run_dir(ids["baseline_depth"]).resolve())
    folder = L.labels_folder(store.run_dir(ids["baseline_depth"]), pipeline["spec"].variant("softennet_pseudo")
                             .config.data.lumen_labels)
    manifest = L.read_labels_manifest(folder)
    assert manifest["frames"] == 36 and manifest["camera_model"] == "double_sphere"
    assert "pseudo-labels: wrote 36 masks" in (store.run_dir(ids["softennet_pseudo"]) / "log.txt").read_text()
    for label in ("softennet_pseudo", "softennet_true"):  # tested on the hidden truth
        metrics = store.metrics(ids[label])
        assert math.isfinite(metrics["abs_rel"]) and math.isfinite(metrics["lumen_iou"])


def yaml_config(store, rid):
    import yaml

    return yaml.safe_load((store.run_dir(rid) / "config.yaml").read_text())


def test_a_rerun_trains_nothing_and_reuses_the_labels(pipeline):
    store, ids = pipeline["store"], pipeline["ids"]
    manifests = list((store.run_dir(ids["baseline_depth"]) / "pseudo_labels").glob("*/manifest.json"))
    assert len(manifests) == 1
    stamp = manifests[0].stat().st_mtime_ns
    proc = cli(["sweep", "run", SPEC, "--store", store.root, "--quiet", "--json"], pipeline["env"])
    assert proc.returncode == 0, proc.stderr
    assert len(json.loads(proc.stdout)["already_done"]) == 3
    assert manifests[0].stat().st_mtime_ns == stamp


def test_a_run_evaluated_on_a_hand_made_simcol3d_set(pipeline, simcol3d_root):
    run_dir = pipeline["store"].run_dir(pipeline["ids"]["softennet_pseudo"])
    own = (run_dir / "metrics.json").read_bytes()
    proc = cli(["eval", run_dir, "--data", f"simcol3d:{simcol3d_root}", "--split", "all", "--json"], pipeline["env"])
    assert proc.returncode == 0, proc.stderr
    metrics = json.loads(proc.stdout)
    assert metrics["n_frames"] == 12 and metrics["camera_model"] == "pinhole"
    for key in ("abs_rel", "rmse", "a1", "lumen_iou", "mean_iou"):
        assert math.isfinite(metrics[key]), key
    assert Path(metrics["folder"], "metrics_frames.csv").is_file() and (run_dir / "metrics.json").read_bytes() == own


def test_the_report_has_the_pseudo_label_table(pipeline):
    out = pipeline["root"] / "report"
    proc = cli(["report", SPEC, "--store", pipeline["store"].root, "--out", out, "--format", "md,json",
                "--no-figures", "--strict"], pipeline["env"])
    assert proc.returncode == 0, proc.stderr
    md = (out / "report.md").read_text()
    assert "pseudo-labels against the true lumen" in md
    for split in ("train", "val", "test"):
        assert f"Baseline Depth (percentile 95): {split} frames" in md
    tables = json.loads((out / "report.json").read_text())["tables"]
    names = [t["name"] for t in tables]
    assert names == ["smoke-pseudo", "smoke-pseudo-pseudo-labels"]
    assert "no finished run" not in md  # every row of both tables has its values


def test_predict_on_the_twins_double_sphere_video(pipeline):
    env, root = pipeline["env"], pipeline["root"]
    data = root / "twin64"  # the twin's camera at twice the training size: outputs in these pixels
    proc = cli(["data", "phantom", "--out", data, "--sequences", "1", "--frames", "6", "--size", "64", "--camera",
                "double_sphere", "--fov", "150", "--xi", "0", "--alpha", "0.3", "--principal-offset", "0.08", "0.05",
                "--video", "--quiet", "--json"], env)
    assert proc.returncode == 0, proc.stderr
    video = Path(json.loads(proc.stdout)["videos"]["files"][0])
    model = root / "model"
    # the depth baseline: predict finds its lumen by the data's rule, so every frame has a centre
    proc = cli(["export", "--run", pipeline["store"].run_dir(pipeline["ids"]["baseline_depth"]), "--out", model,
                "--exporter", "torchscript", "--n-frames", "2", "--latency-repeats", "1", "--quiet"], env)
    assert proc.returncode == 0, proc.stderr
    out = root / "predicted"
    proc = cli(["predict", model / "model.onnx", video, "--out", out, "--reference-depth", data / "Frames_S1",
                "--quiet", "--json"], env)
    assert proc.returncode == 0, proc.stderr
    with open(out / "lumen.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["frame"] for r in rows] == [f"frame_{i:06d}" for i in range(6)]
    for row in rows:
        assert (int(row["width"]), int(row["height"])) == (64, 64) and row["lumen_found"] == "true"
        cx, cy = float(row["centre_x"]), float(row["centre_y"])
        mask = np.asarray(_read(out / "lumen" / f"{row['frame']}.png"))[..., 0] == 255
        assert mask.shape == (64, 64)
        regions, n = ndimage.label(mask, structure=np.ones((3, 3)))
        largest = 1 + int(np.argmax(ndimage.sum(mask, regions, range(1, n + 1))))
        want_y, want_x = ndimage.center_of_mass(regions == largest)
        assert (cx, cy) == pytest.approx((want_x, want_y), abs=1e-3)
        v = np.array([cx - 31.5, cy - 31.5])
        assert [float(row["steer_x"]), float(row["steer_y"])] == pytest.approx(v / np.linalg.norm(v), abs=1e-3)
        assert 0 <= float(row["gt_centre_x"]) <= 63 and math.isfinite(float(row["centre_error_px"]))


def _read(path):
    from softennet.data.images import read_image

    return read_image(path)
