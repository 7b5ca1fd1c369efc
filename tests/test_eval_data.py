"""softennet eval RUN --data DATASET:ROOT: a run (a real SoftEnNet with random weights, 32x32) is
evaluated on a hand-made SimCol3D-layout set (tests/conftest.py: no code of this package rendered
it) with that set's camera at the run's input size; the metrics and per-frame rows go to
RUN/eval/<dataset>-<digest>/, never over the run's own metrics.json."""
from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

from softennet.cli import main
from softennet.evaluation.eval_data import EvalTarget, eval_folder, evaluate_on, target_dataset
from softennet.errors import UserError
from softennet.evaluation.metrics import IoUAccumulator

OWN_METRICS = {"abs_rel": 0.5, "lumen_iou": 0.25}


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, write_checkpoint, tiny_config):
    from softennet.nets.softennet import SoftEnNet

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("evaldata")
    cfg = tiny_config()  # 32 x 32 inputs
    torch.manual_seed(0)
    run_dir = root / "runs" / "abc"
    write_checkpoint(run_dir, cfg, SoftEnNet.from_config(cfg.model))
    (run_dir / "metrics.json").write_text(json.dumps(OWN_METRICS))
    return run_dir


def test_target_dataset_uses_the_sets_camera_at_the_run_size(run_dir, simcol3d_root):
    from softennet.checkpoint import load_run

    cfg = load_run(run_dir).config
    test = target_dataset(cfg, EvalTarget("simcol3d", str(simcol3d_root)))
    assert [s.name for s in test.sequences] == ["S2"]  # the set's own split: the last sequence is test
    item = test[0]
    assert item["target"].shape == (3, 32, 32) and bool(item["has_depth"])
    # cam.txt is fx = fy = 24, cx = 23.5, cy = 19.5 at 48 x 40 px; scaled to 32 x 32 (half-pixel rule)
    sx, sy = 32 / 48, 32 / 40
    expected = [24 * sx, 24 * sy, (23.5 + 0.5) * sx - 0.5, (19.5 + 0.5) * sy - 0.5, 0, 0]
    assert item["cam"].tolist() == pytest.approx(expected, abs=1e-5)
    everything = target_dataset(cfg, EvalTarget("simcol3d", str(simcol3d_root), split="all"))
    assert [s.name for s in everything.sequences] == ["S1", "S2"] and len(everything) == 12
    one = target_dataset(cfg, EvalTarget("simcol3d", str(simcol3d_root), split="val", sequences=("S1",)))
    assert [s.name for s in one.sequences] == ["S1"] and len(one) == 4  # val keeps targets with both neighbours


def test_evaluate_on_writes_metrics_and_frames_beside_the_run(run_dir, simcol3d_root):
    target = EvalTarget("simcol3d", str(simcol3d_root), split="all")
    metrics = evaluate_on(run_dir, target, progress=False)
    folder = eval_folder(run_dir, target)
    assert metrics["folder"] == str(folder) and folder.parent == run_dir / "eval"
    assert folder.name.startswith("simcol3d-")
    for key in ("abs_rel", "rmse", "a1", "lumen_iou", "mean_iou", "photometric"):
        assert math.isfinite(metrics[key]), key
    assert metrics["n_frames"] == 12 and metrics["n_depth_frames"] == 12
    assert metrics["camera_model"] == "pinhole" and metrics["size"] == [32, 32]
    assert metrics["sequences"] == ["S1", "S2"] and metrics["dataset"] == "simcol3d"
    assert json.loads((run_dir / "metrics.json").read_text()) == OWN_METRICS  # the run's own, untouched
    saved = json.loads((folder / "metrics.json").read_text())
    assert saved["abs_rel"] == metrics["abs_rel"] and "folder" not in saved
    with open(folder / "metrics_frames.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert [(r["sequence"], int(r["index"])) for r in rows] == [(s, i) for s in ("S1", "S2") for i in range(6)]
    # the split's values are the reductions of the rows: mean abs_rel, IoU of the summed counts
    assert np.mean([float(r["abs_rel"]) for r in rows]) == pytest.approx(metrics["abs_rel"], rel=1e-9)
    tp, fp, fn, tn = (sum(int(r[k]) for r in rows) for k in ("lumen_tp", "lumen_fp", "lumen_fn", "lumen_tn"))
    iou = IoUAccumulator()
    iou.add_confusion([[tn, fp], [fn, tp]])
    assert iou.compute()["lumen_iou"] == pytest.approx(metrics["lumen_iou"], rel=1e-9, nan_ok=True)
    assert tp + fp + fn + tn == 12 * 32 * 32


def test_other_selections_get_their_own_folder(run_dir, simcol3d_root):
    a = eval_folder(run_dir, EvalTarget("simcol3d", str(simcol3d_root)))
    b = eval_folder(run_dir, EvalTarget("simcol3d", str(simcol3d_root), split="all"))
    c = eval_folder(run_dir, EvalTarget("simcol3d", str(simcol3d_root) + "/"))  # the same folder
    assert a != b and a == c and a != eval_folder(run_dir, EvalTarget("simcol3d", str(simcol3d_root)), "last")


def test_cli_eval_data_json(run_dir, simcol3d_root, capsys):
    rc = main(["eval", str(run_dir), "--data", f"simcol3d:{simcol3d_root}", "--sequences", "S1", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["sequences"] == ["S1"] and out["n_frames"] == 6
    assert {"abs_rel", "lumen_iou"} <= set(out)


@pytest.mark.parametrize("args, message", [
    (["--data", "simcol3d"], "expected DATASET:ROOT"),
    (["--data", "kitti:/x"], "unknown dataset 'kitti'"),
    (["--data", "simcol3d:/no/such/folder"], "no such data folder"),
    (["--split", "all"], "only with --data"),
])
def test_cli_eval_data_errors(run_dir, args, message, capsys):
    rc = main(["eval", str(run_dir), *args])
    assert rc != 0 and message in capsys.readouterr().err


def test_unknown_sequence_is_named(run_dir, simcol3d_root):
    with pytest.raises(UserError, match=r"no sequence S9 \(it has S1, S2\)"):
        evaluate_on(run_dir, EvalTarget("simcol3d", str(simcol3d_root), sequences=("S9",)), progress=False)


def test_sweep_eval_on_evaluates_finished_runs_once_and_the_report_shows_them(tmp_path, simcol3d_root, tiny_sweep,
                                                                               write_checkpoint, monkeypatch):
    from softennet.nets.softennet import SoftEnNet
    from softennet.report.build import build_report
    from softennet.sweep.eval_on import run_eval_on
    from softennet.sweep.spec import load_sweep
    from softennet.sweep.store import RunStore

    monkeypatch.delenv("NO_SUCH_DATA", raising=False)
    path = tiny_sweep(tmp_path, [{"label": "soft"}, {"label": "conv", "overrides": {"model.pathway": "conv"}}],
                      name="evalon", base_overrides={"data.cache_dir": str(tmp_path / "cache")},
                      store=str(tmp_path / "runs"),
                      eval_on=[{"dataset": "simcol3d", "root": str(simcol3d_root), "split": "all"},
                               {"dataset": "ucl2019", "root": "${NO_SUCH_DATA}"}])
    spec = load_sweep(path)
    store = RunStore(tmp_path / "runs")
    soft = spec.variant("soft")
    torch.manual_seed(0)
    write_checkpoint(store.run_dir(soft.id), soft.config, SoftEnNet.from_config(soft.config.model))
    (store.run_dir(soft.id) / "metrics.json").write_text(json.dumps(OWN_METRICS))  # done; "conv" never ran
    first = run_eval_on([spec], store)
    assert first.evaluated == [f"soft ({soft.id}) on simcol3d (all split)"] and first.failed == {}
    assert len(first.skipped) == 1 and "eval_on[1] (ucl2019): root: not set (NO_SUCH_DATA is unset)" in first.skipped[0]
    again = run_eval_on([spec], store)
    assert again.evaluated == [] and again.already == 1
    from softennet.report.aggregate import MissingRunWarning

    with pytest.warns(MissingRunWarning, match=r"evalon-on-simcol3d-0: conv: no finished run"):
        report = build_report([path], tmp_path / "report", formats=("md", "json"), figures=False)
    (table,) = [t for t in report.extra_tables if t.data_label == "simcol3d"]
    rows = {row.label: row for row in table.rows}
    saved = json.loads((eval_folder(store.run_dir(soft.id), spec.eval_on[0].target()) / "metrics.json").read_text())
    assert rows["soft"].cells["abs_rel"].mean == pytest.approx(saved["abs_rel"])
    assert rows["conv"].cells["abs_rel"].text is None and rows["conv"].note is not None  # not trained: a dash
    assert "evaluated on simcol3d (all split)" in (tmp_path / "report" / "report.md").read_text()
