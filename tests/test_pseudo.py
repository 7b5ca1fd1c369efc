"""Pseudo-labels (softennet/training/pseudo.py, softennet/data/labels.py): a tiny depth-only run (trained here,
2 steps on a 32 px double-sphere phantom with hidden labels) gives one 8-bit mask per frame, equal
to the 95th-percentile rule applied by hand to its predicted depth; the set is written once and
reused; its agreement with the true lumen is what the masks and the truth give; a dependent
dataset trains on the masks and tests on the truth."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from softennet.config import config_hash
from softennet.data import labels as L
from softennet.data import readers as R
from softennet.data.images import read_image
from softennet.errors import DataError, UserError
from softennet.training.pseudo import ensure_pseudo_labels, resolve_source

@pytest.fixture(scope="module")
def tiny(tiny_config):
    """``tiny(**overrides)``: the pseudo-label smoke sweep's base (a 150 deg double-sphere phantom with an
    off-centre principal point, 3 x 12 frames at 32 px, labels hidden; 2 steps) with ``overrides``."""
    return lambda **overrides: tiny_config(base_from="smoke_pseudo", **overrides)


@pytest.fixture(scope="module")
def depth_run(tmp_path_factory, tiny):
    """The depth-only run the pseudo-labels come from (its folder gets the labels: not shared)."""
    from softennet.training.train import train

    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("pseudo")
    cfg = tiny(**{"model.tasks": ["depth"], "model.pathway": "none"})
    train(cfg, root / "runs" / "depth", progress=False)
    return {"root": root, "run_dir": root / "runs" / "depth", "cfg": cfg}


@pytest.fixture(scope="module")
def dependent(depth_run, tiny):
    """``dependent(**lumen)``: a configuration whose lumen labels come from the depth run."""
    return lambda **lumen: resolve_source(tiny(**{"data.lumen_labels": {"from": str(depth_run["run_dir"]), **lumen}}))


def phantom_sequences(cfg):
    """The sequences of the phantom ``cfg`` trains on (rendered in the cache)."""
    from softennet.data.pairs import resolve_root

    return R.read_phantom(resolve_root(cfg.data))


def test_resolve_source_fills_in_the_run_id_and_place(depth_run, dependent, tiny):
    cfg = dependent()
    lumen = cfg.data.lumen_labels
    assert lumen.run == config_hash(depth_run["cfg"]) and lumen.run_dir == str(depth_run["run_dir"].resolve())
    with pytest.raises(UserError, match=r"'nowhere' is not a run directory"):
        resolve_source(tiny(**{"data.lumen_labels": {"from": "nowhere"}}))
    wrong = tiny(**{"data.lumen_labels": {"from": str(depth_run["run_dir"]), "run": "0" * 12}})
    with pytest.raises(UserError, match=f"holds run {lumen.run}, expected run 000000000000"):
        resolve_source(wrong)


def _expected_masks(run_dir, seqs):
    """The rule by hand: each frame resized as training does, the run's depth, a pixel is lumen at
    or above numpy's 95th percentile of that frame's depth."""
    from softennet.checkpoint import load_run

    run = load_run(run_dir)
    out = {}
    with torch.no_grad():
        for seq in seqs:
            for pos, frame in enumerate(seq.frames):
                img = torch.from_numpy(R.load_frame(seq, pos)).permute(2, 0, 1)[None]
                img = F.interpolate(img, size=(32, 32), mode="bilinear", align_corners=False, antialias=True).clamp(0, 1)
                depth = run.model.depth(run.model(img)["disp"][0])[0, 0].double().numpy()
                out[(seq.name, frame.stem)] = (depth >= np.percentile(depth, 95)).astype(np.int64)
    return out


def test_labels_are_the_percentile_rule_on_the_predicted_depth(depth_run, dependent):
    cfg = dependent()
    folder = ensure_pseudo_labels(cfg.data.lumen_labels, progress=False)
    assert folder == depth_run["run_dir"] / "pseudo_labels" / L.rule_hash(cfg.data.lumen_labels)
    seqs = phantom_sequences(depth_run["cfg"])
    expected = _expected_masks(depth_run["run_dir"], seqs)
    files = sorted(folder.rglob("*.png"))
    assert len(files) == len(expected) == 36
    for (seq, stem), want in expected.items():
        codes = read_image(folder / seq / f"{stem}.png")
        assert codes.dtype == np.uint8 and codes.shape == (32, 32, 1)
        assert set(np.unique(codes)) <= {0, 255}
        assert np.array_equal(codes[..., 0] == 255, want.astype(bool)), (seq, stem)
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["run"] == config_hash(depth_run["cfg"]) and manifest["frames"] == 36
    assert manifest["percentile"] == 95.0 and manifest["size"] == [32, 32]
    assert manifest["camera_model"] == "double_sphere"
    assert not list(folder.parent.glob(".tmp-*"))


def test_agreement_with_the_true_lumen_is_recomputed_from_the_masks(depth_run, dependent):
    from softennet.data.pairs import lumen_from_depth, resize_nearest
    from softennet.evaluation.metrics import IoUAccumulator

    folder = ensure_pseudo_labels(dependent().data.lumen_labels, progress=False)
    manifest = json.loads((folder / "manifest.json").read_text())
    seqs = {s.name: s for s in phantom_sequences(depth_run["cfg"])}
    for split, want in manifest["truth_agreement"].items():
        iou = IoUAccumulator()
        for name in want["sequences"]:
            seq = seqs[name]
            for pos, frame in enumerate(seq.frames):
                truth = lumen_from_depth(resize_nearest(torch.from_numpy(R.load_depth(seq, pos))[None], (32, 32))[0])
                iou.update(L.load_mask(folder, name, frame), truth.numpy())
        assert iou.compute()["lumen_iou"] == pytest.approx(want["lumen_iou"], rel=1e-12), split
    assert sorted(manifest["truth_agreement"]) == ["test", "train", "val"]


def test_the_set_is_written_once_and_reused(depth_run, dependent, monkeypatch):
    lumen = dependent().data.lumen_labels
    folder = ensure_pseudo_labels(lumen, progress=False)
    stamps = {p: p.stat().st_mtime_ns for p in folder.rglob("*")}

    def recompute(*args, **kwargs):
        raise AssertionError("the pseudo-labels were computed again")

    monkeypatch.setattr("softennet.training.pseudo.compute_pseudo_labels", recompute)
    assert ensure_pseudo_labels(lumen, progress=False) == folder
    assert {p: p.stat().st_mtime_ns for p in folder.rglob("*")} == stamps
    other = dependent(percentile=90).data.lumen_labels  # another rule: another set
    with pytest.raises(AssertionError, match="computed again"):
        ensure_pseudo_labels(other, progress=False)
    assert not L.labels_folder(depth_run["run_dir"], other).exists()
    assert not list(folder.parent.glob(".tmp-*"))  # the failed computation left nothing behind


def test_a_dependent_trains_on_the_masks_and_tests_on_the_truth(depth_run, dependent):
    from softennet.data.pairs import build_datasets

    cfg = dependent()
    folder = ensure_pseudo_labels(cfg.data.lumen_labels, progress=False)
    ds = build_datasets(cfg.data)
    item = ds["train"][0]
    seq, t, s = ds["train"].pair(0)
    assert torch.equal(item["lumen_target"], torch.from_numpy(L.load_mask(folder, seq.name, seq.frames[t])))
    assert torch.equal(item["lumen_source"], torch.from_numpy(L.load_mask(folder, seq.name, seq.frames[s])))
    assert not bool(item["has_depth"]) and not bool(item["has_pose"])  # train_labels: none still hides the rest
    test = ds["test"][0]
    assert bool(test["has_depth"])  # the test split keeps the phantom's truth
    from softennet.data.pairs import lumen_from_depth

    assert torch.equal(test["lumen_target"], lumen_from_depth(test["depth_target"][0]))


def test_errors_name_the_run(depth_run, tmp_path, write_checkpoint, tiny, tiny_config):
    from softennet.nets.softennet import SoftEnNet

    lumen_only = tiny_config(**{"model.tasks": ["lumen"], "model.pathway": "none"})
    write_checkpoint(tmp_path / "lumen", lumen_only, SoftEnNet.from_config(lumen_only.model))
    cfg = tiny(**{"data.lumen_labels": {"from": str(tmp_path / "lumen")}})
    with pytest.raises(DataError, match="is not finished"):
        ensure_pseudo_labels(resolve_source(cfg).data.lumen_labels, progress=False)
    (tmp_path / "lumen" / "metrics.json").write_text("{}")
    with pytest.raises(DataError, match="has no depth task"):
        ensure_pseudo_labels(resolve_source(cfg).data.lumen_labels, progress=False)
    unlocated = tiny(**{"data.lumen_labels": {"from": "depth", "run": "abc"}}).data.lumen_labels
    with pytest.raises(DataError, match="run_dir is unset"):
        ensure_pseudo_labels(unlocated, progress=False)
    missing = L.labels_folder(tmp_path / "lumen", unlocated)
    with pytest.raises(DataError, match="no pseudo-label for frame FrameBuffer_0003.png of sequence S1"):
        L.load_mask(missing, "S1", "FrameBuffer_0003.png")


def test_a_lumen_task_on_hidden_labels_needs_pseudo_labels(tmp_path, tiny):
    from softennet.errors import UserError
    from softennet.training.train import train

    # both tasks, the truth hidden, no lumen_labels: the lumen head would learn nothing
    with pytest.raises(UserError, match=r"data\.train_labels: 'none' hides the lumen labels.*data\.lumen_labels"):
        train(tiny(), tmp_path / "run", progress=False)
