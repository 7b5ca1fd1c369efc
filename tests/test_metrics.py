"""Depth metrics, IoU and evaluate() against hand-computed values."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch import nn

from softennet.config import EvalConfig
from softennet.evaluation.metrics import IoUAccumulator, _eval_indices, depth_metrics, evaluate


def test_depth_metrics_hand_computed():
    gt = np.array([1.0, 2.0, 4.0, 8.0])
    pred = 3.0 * np.array([1.0, 2.0, 4.0, 16.0])  # medians 3 and 9: scale 1/3 -> [1, 2, 4, 16]
    m = depth_metrics(pred, gt)
    assert m["scale"] == pytest.approx(1 / 3)
    assert m["abs_rel"] == pytest.approx(0.25)  # (8/8)/4
    assert m["sq_rel"] == pytest.approx(2.0)  # (64/8)/4
    assert m["rmse"] == pytest.approx(4.0)  # sqrt(64/4)
    assert m["rmse_log"] == pytest.approx(math.log(2) / 2)  # sqrt(log(2)^2 / 4)
    assert (m["a1"], m["a2"], m["a3"]) == pytest.approx((0.75, 0.75, 0.75))  # ratio 2 > 1.25^3
    assert m["n_valid"] == 4


def test_depth_metrics_scale_invariance_and_tensors():
    rng = np.random.default_rng(0)
    gt = rng.uniform(0.5, 19.0, size=(8, 8))
    m = depth_metrics(torch.from_numpy(2.0 * gt).float(), torch.from_numpy(gt).float())
    assert m["scale"] == pytest.approx(0.5, rel=1e-6)
    assert m["abs_rel"] == pytest.approx(0.0, abs=1e-6) and m["rmse"] == pytest.approx(0.0, abs=1e-5)
    assert m["a1"] == 1.0


def test_depth_metrics_mask_and_clamp():
    # gt 0, gt 20 (the cap: "20 cm or farther") and gt 25 are outside (1e-3, 20): ignored whatever
    # pred says there
    gt = np.array([10.0, 10.0, 10.0, 19.9, 0.0, 25.0, 20.0])
    pred = np.array([1.0, 1.0, 1.0, 100.0, 1e-9, 1e6, 3.0])
    m = depth_metrics(pred, gt)
    # scale = 10 / 1; the last valid pixel becomes 1000, clamped to 20
    assert m["scale"] == pytest.approx(10.0) and m["n_valid"] == 4
    assert m["abs_rel"] == pytest.approx((0.1 / 19.9) / 4, rel=1e-12)
    # the mask is strict at both ends, as Monodepth2's evaluate_depth: gt exactly 20 and 1e-3 are out
    assert depth_metrics(np.array([5.0, 5.0, 5.0]), np.array([1e-3, 20.0, 19.99]))["n_valid"] == 1
    with pytest.raises(ValueError, match=r"no valid ground-truth pixel \(0.001 < gt < 20.0 cm\)"):
        depth_metrics(np.array([5.0, 5.0]), np.array([20.0, 20.0]))


def _capped_colon(n=64):
    """A synthetic frame with a far lumen: true depth 2-40 cm, peaking at the centre, stored capped at
    20 cm (15.6% of the pixels read exactly 20: "20 cm or farther"); a prediction that compresses the
    far field (depth ** 0.55, before median scaling)."""
    yy, xx = np.mgrid[0:n, 0:n]
    r2 = ((xx - n / 2 + 0.5) ** 2 + (yy - n / 2 + 0.5) ** 2) / (n / 2) ** 2
    true = 2.0 + 38.0 * np.exp(-r2 / (2 * 0.365 ** 2))
    return true ** 0.55, np.minimum(true, 20.0)


def test_depth_metrics_leave_out_the_depth_cap():
    pred, gt = _capped_colon()
    assert np.mean(gt == 20.0) == 640 / 4096 == 0.15625
    m = depth_metrics(pred, gt)
    # the reference: the Eigen metrics by hand over the pixels strictly inside (1e-3, 20)
    keep = (gt > 1e-3) & (gt < 20.0)
    g, p = gt[keep], pred[keep]
    p = np.clip(p * np.median(g) / np.median(p), 1e-3, 20.0)
    assert m["n_valid"] == keep.sum() == 4096 - 640
    assert m["rmse"] == pytest.approx(math.sqrt(np.mean((g - p) ** 2)), rel=1e-12)
    assert m["abs_rel"] == pytest.approx(np.mean(np.abs(g - p) / g), rel=1e-12)
    # scoring the capped pixels as 20 cm (the inclusive mask) inflates the far-field error: RMSE
    # 2.97 -> 3.52 here (the phantom's measurement: 2.82 -> 3.60)
    inclusive = depth_metrics(pred, gt, max_depth=np.nextafter(20.0, np.inf))
    assert inclusive["n_valid"] == 4096
    assert m["rmse"] == pytest.approx(2.969, abs=1e-3) and inclusive["rmse"] == pytest.approx(3.522, abs=1e-3)
    assert inclusive["abs_rel"] > m["abs_rel"] and inclusive["a1"] < m["a1"]


def test_depth_metrics_threshold_is_strict():
    gt = np.array([1.0, 2.0, 3.0])
    pred = np.array([1.25, 2.0, 3.0])  # medians 2 and 2: scale 1, ratio exactly 1.25 at pixel 0
    m = depth_metrics(pred, gt)
    assert m["a1"] == pytest.approx(2 / 3) and m["a2"] == 1.0


def test_depth_metrics_errors_name_the_problem():
    with pytest.raises(ValueError, match="same shape"):
        depth_metrics(np.ones(3), np.ones(4))
    with pytest.raises(ValueError, match="no valid ground-truth"):
        depth_metrics(np.ones(3), np.zeros(3))
    with pytest.raises(ValueError, match="finite and positive"):
        depth_metrics(np.array([1.0, np.nan]), np.ones(2))


def test_iou_tiny_confusion():
    acc = IoUAccumulator()
    acc.update(np.array([0, 1, 1, 1, 0, 1]), np.array([0, 0, 1, 1, 1, -1]))
    np.testing.assert_array_equal(acc.confusion, [[1, 1], [1, 2]])
    iou = acc.iou()
    assert iou[0] == pytest.approx(1 / 3) and iou[1] == pytest.approx(0.5)
    out = acc.compute()
    assert out["lumen_iou"] == pytest.approx(0.5) and out["mean_iou"] == pytest.approx(5 / 12)


def test_iou_accumulates_over_images_like_one_big_image():
    rng = np.random.default_rng(1)
    preds = [rng.integers(0, 2, (5, 7)) for _ in range(4)]
    gts = [np.where(rng.random((5, 7)) < 0.1, -1, rng.integers(0, 2, (5, 7))) for _ in range(4)]
    acc = IoUAccumulator()
    for p, g in zip(preds, gts):
        acc.update(torch.from_numpy(p), torch.from_numpy(g))
    P, G = np.concatenate([p.ravel() for p in preds]), np.concatenate([g.ravel() for g in gts])
    for c in (0, 1):  # explicit counting
        tp = sum(1 for p, g in zip(P, G) if g != -1 and p == c and g == c)
        fp = sum(1 for p, g in zip(P, G) if g != -1 and p == c and g != c)
        fn = sum(1 for p, g in zip(P, G) if g != -1 and p != c and g == c)
        assert acc.iou()[c] == pytest.approx(tp / (tp + fp + fn))


def test_iou_absent_class_and_bad_labels():
    acc = IoUAccumulator()
    acc.update(np.zeros(4, dtype=int), np.zeros(4, dtype=int))
    out = acc.compute()
    assert math.isnan(out["lumen_iou"]) and out["mean_iou"] == 1.0
    with pytest.raises(ValueError, match="labels must be in 0..1"):
        acc.update(np.array([0, 2]), np.array([0, 1]))
    with pytest.raises(ValueError, match="same shape"):
        acc.update(np.zeros(3), np.zeros(4))


def test_eval_indices_even_spacing():
    assert _eval_indices(10, None) == list(range(10))
    assert _eval_indices(10, 20) == list(range(10))
    assert _eval_indices(10, 3) == [0, 4, 9]
    with pytest.raises(ValueError, match="max_frames"):
        _eval_indices(10, 0)


# ---------------------------------------------------------------------------------------------
# evaluate() with a small model whose prediction we know


class _ConstDepthFrames(torch.utils.data.Dataset):
    """Frame i: a constant image whose grey level encodes that frame's (constant) depth; lumen where
    the right half of the image is; frame 3 has no depth."""

    split = "test"

    def __init__(self, n=6, size=8):
        self.n, self.size = n, size

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        depth = 2.0 + i
        s = self.size
        image = torch.full((3, s, s), depth / 20.0)
        image[:, :, s // 2:] += 0.01  # the lumen half
        lumen = torch.zeros(s, s, dtype=torch.long)
        lumen[:, s // 2:] = 1
        lumen[0, 0] = -1
        has = i != 3
        return {"target": image, "depth_target": torch.full((1, 2 * s, 2 * s), depth if has else 0.0),
                "has_depth": torch.tensor(has), "lumen_target": lumen}


class _KnownModel(nn.Module):
    """Predicts ``factor`` times the depth encoded in the image (at the input resolution, half the GT
    size) and lumen on the brighter right half; records the train flag it ran with."""

    def __init__(self, factor=2.0, depth=True, lumen=True):
        super().__init__()
        self.factor, self.has_d, self.has_l = factor, depth, lumen
        self.bn = nn.BatchNorm2d(3)
        self.seen_training = []
        self.min_depth, self.max_depth = 0.1, 20.0

    def depth(self, disp):
        from softennet.geometry.depth import disp_to_depth

        return disp_to_depth(disp, self.min_depth, self.max_depth)

    def forward(self, image):
        self.seen_training.append(self.training)
        _ = self.bn(image)
        out = {}
        if self.has_d:
            depth = self.factor * image[:, :1, :, :1].expand(-1, 1, *image.shape[-2:]) * 20.0
            disp = (1.0 / depth - 1.0 / self.max_depth) / (1.0 / self.min_depth - 1.0 / self.max_depth)
            out["disp"] = [disp]
        if self.has_l:
            right = (image[:, :1] > image[:, :1, :, :1]).float()
            out["lumen_logits"] = torch.cat([1 - right, right], 1)
        return out


def test_evaluate_known_model():
    ds = _ConstDepthFrames()
    model = _KnownModel(factor=2.0)
    model.train()
    res = evaluate(model, ds, EvalConfig(batch_size=4), "cpu")
    assert model.training and model.seen_training == [False, False]  # eval inside, train restored
    assert res["n_frames"] == 6 and res["n_depth_frames"] == 5  # frame 3 has no depth
    assert res["abs_rel"] == pytest.approx(0.0, abs=1e-5) and res["a1"] == 1.0
    assert res["scale_median"] == pytest.approx(0.5, rel=1e-5)
    assert res["scale_std"] == pytest.approx(0.0, abs=1e-5)
    assert res["lumen_iou"] == 1.0 and res["mean_iou"] == 1.0


def test_evaluate_task_off_gives_no_keys_and_max_frames():
    ds = _ConstDepthFrames()
    res = evaluate(_KnownModel(depth=False), ds, EvalConfig(batch_size=2), "cpu", max_frames=3)
    assert res["n_frames"] == 3
    assert not {"abs_rel", "a1", "scale_median"} & set(res) and "lumen_iou" in res
    res = evaluate(_KnownModel(lumen=False), ds, EvalConfig(batch_size=2), "cpu")
    assert "lumen_iou" not in res and "mean_iou" not in res and "abs_rel" in res


def test_evaluate_matches_per_image_average():
    """A model with a per-pixel error: evaluate's numbers are the mean of depth_metrics per image."""

    class Noisy(_KnownModel):
        def forward(self, image):
            out = super().forward(image)
            ramp = torch.linspace(0.9, 1.1, image.shape[-1]).view(1, 1, 1, -1)
            out["disp"] = [out["disp"][0] * ramp]
            return out

    ds = _ConstDepthFrames(n=4, size=8)
    model = Noisy(lumen=False)
    res = evaluate(model, ds, EvalConfig(batch_size=3), "cpu")
    import torch.nn.functional as F

    per = []
    for i in (0, 1, 2):  # frame 3 has no depth
        item = ds[i]
        disp = model(item["target"][None])["disp"][0]
        disp = F.interpolate(disp, size=(16, 16), mode="bilinear", align_corners=False)
        per.append(depth_metrics(model.depth(disp)[0, 0], item["depth_target"][0]))
    for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1"):
        assert res[k] == pytest.approx(np.mean([p[k] for p in per]), rel=1e-6)
    assert res["abs_rel"] > 0.01


# ---------------------------------------------------------------------------------------------
# softennet eval RUN_DIR


def _simcol_fixture(root, names=("S1", "S2", "S3"), n=5, size=32):
    """A tiny SimCol3D-layout data set: random frames, smooth 16-bit depth, straight-line poses."""
    from softennet.data import images as I

    rng = np.random.default_rng(0)
    root.mkdir(parents=True, exist_ok=True)
    (root / "cam.txt").write_text(f"{size / 2} 0 {(size - 1) / 2} 0 {size / 2} {(size - 1) / 2} 0 0 1")
    yy, xx = np.mgrid[0:size, 0:size]
    for name in names:
        folder = root / f"Frames_{name}"
        for i in range(n):
            I.write_png(folder / f"FrameBuffer_{i:04d}.png", rng.integers(0, 256, (size, size, 3)).astype(np.uint8))
            depth_cm = 2.0 + 10.0 * np.exp(-((xx - size / 2) ** 2 + (yy - size / 2) ** 2) / (2 * (size / 4) ** 2))
            code = np.round(depth_cm / 20.0 * 65280).astype(np.uint16)
            I.write_png(folder / f"Depth_{i:04d}.png", code[..., None])
        np.savetxt(root / f"SavedPosition_{name}.txt", np.array([[0.0, 0.0, 0.3 * i] for i in range(n)]))
        np.savetxt(root / f"SavedRotationQuaternion_{name}.txt", np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)))


@pytest.fixture
def run_dir(tmp_path, write_checkpoint):
    from softennet.config import load_config
    from softennet.nets.softennet import SoftEnNet

    data = tmp_path / "data"
    _simcol_fixture(data)
    cfg = load_config({"data": {"dataset": "simcol3d", "root": str(data), "height": 32, "width": 32},
                       "model": {"tasks": ["depth", "lumen"], "pathway": "conv"},
                       "eval": {"batch_size": 4}, "device": "cpu"})
    run = tmp_path / "run"
    torch.manual_seed(0)
    model = SoftEnNet.from_config(cfg.model)
    write_checkpoint(run, cfg, model, "best", epochs_completed=3, global_step=12)
    return run, cfg, model


def test_eval_command_json_matches_direct_evaluate(run_dir, capsys):
    import json

    from softennet.cli import main
    from softennet.data.pairs import build_datasets

    run, cfg, model = run_dir
    assert main(["eval", str(run), "--json"]) == 0
    got = json.loads(capsys.readouterr().out)
    test = build_datasets(cfg.data)["test"]
    direct = evaluate(model, test, cfg.eval, "cpu")
    assert got["n_frames"] == len(test) == 5  # the last sequence is the test split
    assert got["split"] == "test" and got["checkpoint"] == "best" and got["epochs_completed"] == 3
    assert got["global_step"] == 12
    for k in ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3", "lumen_iou", "mean_iou", "scale_median"):
        assert got[k] == pytest.approx(direct[k], rel=1e-6, abs=1e-9)
    assert 0 <= got["a1"] <= got["a2"] <= got["a3"] <= 1
    # the table form prints every metric name
    assert main(["eval", str(run), "--split", "val", "--quiet"]) == 0
    table = capsys.readouterr().out
    assert "abs_rel" in table and "lumen_iou" in table and "val" in table


def test_eval_command_errors_name_the_file(run_dir, tmp_path, capsys):
    from softennet.cli import main

    run, _, _ = run_dir
    assert main(["eval", str(run), "--checkpoint", "last"]) == 2
    err = capsys.readouterr().err
    assert "last.pt" in err and "available: best" in err
    assert main(["eval", str(tmp_path / "nope")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["eval", str(run), "--max-frames", "0"]) == 2
    assert "--max-frames" in capsys.readouterr().err
    torch.save({"weights": {}}, run / "checkpoints" / "last.pt")
    assert main(["eval", str(run), "--checkpoint", "last"]) == 2
    assert "expected a dict with key 'model'" in capsys.readouterr().err
    (run / "config.yaml").unlink()
    assert main(["eval", str(run)]) == 2
    assert "config.yaml: missing" in capsys.readouterr().err


def test_eval_command_writes_the_frame_table_of_the_split_it_evaluates(run_dir, capsys):
    import json

    from softennet.cli import main
    from softennet.report.frame_metrics import default_metric_stats, read_frame_table

    run, _, _ = run_dir
    assert main(["eval", str(run), "--json"]) == 0
    out = capsys.readouterr()
    got = json.loads(out.out)
    assert f"per-frame metrics: {run / 'metrics_frames.csv'}" in out.err
    table = read_frame_table(run / "metrics_frames.csv")
    # the test split is sequence S3; frames are named by the index in their file names
    assert table.frames == tuple(("S3", i) for i in range(5)) and got["n_frames"] == 5
    stats = default_metric_stats()
    for key in ("abs_rel", "rmse", "a1", "lumen_iou", "mean_iou"):
        assert stats[key].table_value(table) == pytest.approx(got[key], rel=1e-12), key
    test_bytes = (run / "metrics_frames.csv").read_bytes()
    # another split never replaces the test table
    assert main(["eval", str(run), "--split", "val", "--quiet"]) == 0
    assert read_frame_table(run / "metrics_frames_val.csv").frames == tuple(("S2", i) for i in range(1, 4))
    assert (run / "metrics_frames.csv").read_bytes() == test_bytes
    # a --max-frames subset goes only where --frames-csv says
    assert main(["eval", str(run), "--max-frames", "2", "--quiet"]) == 0
    assert "per-frame table not written: --max-frames" in capsys.readouterr().err
    assert (run / "metrics_frames.csv").read_bytes() == test_bytes
    assert main(["eval", str(run), "--max-frames", "2", "--quiet", "--frames-csv", str(run / "sub.csv")]) == 0
    assert read_frame_table(run / "sub.csv").frames == (("S3", 0), ("S3", 4))


def test_ensure_frame_metrics_re_evaluates_a_finished_run_and_checks_metrics_json(run_dir):
    import json
    import warnings

    from softennet.errors import DataError
    from softennet.evaluation.run_eval import (FrameMetricsMismatchError, FrameMetricsMismatchWarning,
                                               ensure_frame_metrics, evaluate_checkpoint)

    run, _, _ = run_dir
    with pytest.raises(DataError, match="metrics.json: missing; .* is not a finished run"):
        ensure_frame_metrics(run)
    assert not (run / "metrics_frames.csv").exists()
    metrics = evaluate_checkpoint(run, "test").metrics  # what the trainer's final evaluation writes
    (run / "metrics.json").write_text(json.dumps(metrics))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        table = ensure_frame_metrics(run, device="cpu")
        assert table == run / "metrics_frames.csv" and ensure_frame_metrics(run) == table  # the second: a check only
    written = table.read_bytes()
    # a metrics.json the frames do not reproduce (another evaluation protocol): a warning naming the
    # metric and both values, or with strict an error
    (run / "metrics.json").write_text(json.dumps({**metrics, "abs_rel": metrics["abs_rel"] * 1.01}))
    with pytest.warns(FrameMetricsMismatchWarning, match=r"metrics_frames.csv does not reproduce .*metrics.json"
                                                         r".*abs_rel: [0-9.]+ from the frames"):
        ensure_frame_metrics(run)
    with pytest.raises(FrameMetricsMismatchError, match="abs_rel"):
        ensure_frame_metrics(run, strict=True)
    table.unlink()
    with pytest.raises(FrameMetricsMismatchError, match="abs_rel"):
        ensure_frame_metrics(run, strict=True)
    assert not table.exists()  # strict writes no table that disagrees
    with pytest.warns(FrameMetricsMismatchWarning, match="abs_rel"):
        ensure_frame_metrics(run)
    assert table.read_bytes() == written  # the table is what the checkpoint scores now


# the validation photometric error: identity pose equals the unwarped error, the true pose beats it


def _rotation_y(angle: float) -> torch.Tensor:
    c, s = math.cos(angle), math.sin(angle)
    T = torch.eye(4)
    T[0, 0], T[0, 2], T[2, 0], T[2, 2] = c, s, -s, c
    return T


class _RotatedPairs(torch.utils.data.Dataset):
    """Pairs of a smooth random texture (target) and that texture seen after a known camera rotation
    (source, made with view_synthesis from the inverse rotation); ``T_t2s`` is the rotation."""

    split = "val"
    camera_model = "pinhole"

    def __init__(self, n=4, size=32, angle=0.06):
        from softennet.geometry.pose import invert_pose
        from softennet.geometry.warp import view_synthesis

        gen = torch.Generator().manual_seed(0)
        noise = torch.rand(n, 3, size // 4, size // 4, generator=gen)
        self.target = torch.nn.functional.interpolate(noise, size=(size, size), mode="bicubic", align_corners=False).clamp(0, 1)
        self.cam = torch.tensor([size / 2, size / 2, (size - 1) / 2, (size - 1) / 2, 0.0, 0.0])
        self.T = _rotation_y(angle)
        depth = torch.full((n, 1, size, size), 5.0)
        self.source = view_synthesis(self.target, depth, invert_pose(self.T[None]).expand(n, 4, 4), self.cam)["image"]

    def __len__(self):
        return self.target.shape[0]

    def __getitem__(self, i):
        s = self.target.shape[-1]
        return {"target": self.target[i], "source": self.source[i], "cam": self.cam, "T_t2s": self.T,
                "depth_target": torch.full((1, s, s), 5.0), "has_depth": torch.tensor(True)}


class _FixedPoseModel(nn.Module):
    """Constant disparity; ``pose`` returns the same transform for every pair."""

    def __init__(self, T):
        super().__init__()
        self.T = T
        self.min_depth, self.max_depth = 0.1, 20.0

    def depth(self, disp):
        from softennet.geometry.depth import disp_to_depth

        return disp_to_depth(disp, self.min_depth, self.max_depth)

    def forward(self, image):
        return {"disp": [torch.full_like(image[:, :1], 0.3)]}

    def pose(self, target, source, source_after=None):
        return self.T.expand(target.shape[0], 4, 4)


def test_evaluate_photometric_identity_pose_equals_the_unwarped_error():
    ds = _RotatedPairs()
    res = evaluate(_FixedPoseModel(torch.eye(4)), ds, EvalConfig(batch_size=3), "cpu")
    assert res["photometric_identity"] > 0.02
    assert res["photometric"] == pytest.approx(res["photometric_identity"], abs=1e-6)


def test_evaluate_photometric_true_pose_beats_the_unwarped_error():
    ds = _RotatedPairs()
    true = evaluate(_FixedPoseModel(ds.T), ds, EvalConfig(batch_size=4), "cpu")
    wrong = evaluate(_FixedPoseModel(_rotation_y(-0.06)), ds, EvalConfig(batch_size=4), "cpu")
    assert true["photometric"] < 0.3 * true["photometric_identity"]
    assert wrong["photometric"] > true["photometric_identity"]  # turning the other way doubles the shift


def test_evaluate_without_pose_has_no_photometric_keys():
    ds = _ConstDepthFrames()
    res = evaluate(_KnownModel(), ds, EvalConfig(batch_size=2), "cpu")
    assert "photometric" not in res and "photometric_identity" not in res


# ---------------------------------------------------------------------------------------------
# the split of evaluate: per-frame values, their table, the registry's reductions


class _LabelledPairs(_RotatedPairs):
    """_RotatedPairs with a lumen label (bright pixels; one unlabelled row) and frame 1 without depth."""

    def __getitem__(self, i):
        item = super().__getitem__(i)
        label = (item["target"][0] > 0.5).long()
        label[0] = -1
        return {**item, "lumen_target": label, "has_depth": torch.tensor(i != 1)}


class _AllTasksModel(_FixedPoseModel):
    """Depth varying over the image (so the Eigen metrics are not zero), the fixed pose, and lumen
    where the green channel is bright (disagreeing with the red-channel label on some pixels)."""

    def forward(self, image):
        ramp = torch.linspace(0.2, 0.4, image.shape[-1]).view(1, 1, 1, -1).expand(image.shape[0], 1, *image.shape[-2:])
        green = (image[:, 1:2] > 0.5).float()
        return {"disp": [ramp.contiguous()], "lumen_logits": torch.cat([1 - green, green], 1)}


def test_evaluate_gives_every_registered_metric_and_only_those():
    from softennet.metric_registry import FRAME_COLUMNS, METRICS

    ds = _LabelledPairs(n=5)
    res = evaluate(_AllTasksModel(_rotation_y(0.03)), ds, EvalConfig(batch_size=2), "cpu")
    assert set(res) - {"n_frames", "n_depth_frames"} == set(METRICS)
    assert res["n_frames"] == 5 and res["n_depth_frames"] == 4
    batch = next(iter(torch.utils.data.DataLoader(ds, batch_size=3)))
    from softennet.evaluation.metrics import batch_frame_values

    values = batch_frame_values(_AllTasksModel(torch.eye(4)), batch, "pinhole", torch.device("cpu"))
    assert list(values) == list(FRAME_COLUMNS) and all(len(v) == 3 for v in values.values())
    assert values["abs_rel"][1] is None and values["abs_rel"][0] > 0  # frame 1 has no depth


def test_frame_values_reduce_to_evaluate_and_pool_lumen_counts():
    from softennet.evaluation.metrics import FrameValues, confusion_counts, evaluate_frames

    ds = _LabelledPairs(n=5)
    model = _AllTasksModel(_rotation_y(0.03))
    frames = evaluate_frames(model, ds, EvalConfig(batch_size=2), "cpu", max_frames=4)
    res = evaluate(model, ds, EvalConfig(batch_size=3), "cpu", max_frames=4)
    assert frames.summary() == pytest.approx(res, rel=1e-12)
    rows = frames.rows()
    assert [r["dataset_index"] for r in rows] == [0, 1, 3, 4]
    with_depth = [r for r in rows if r["abs_rel"] is not None]
    assert res["abs_rel"] == pytest.approx(np.mean([r["abs_rel"] for r in with_depth]), rel=1e-12)
    assert res["scale_median"] == pytest.approx(np.median([r["scale"] for r in with_depth]), rel=1e-12)
    # the split's IoU is over the pooled pixels, not a mean of per-frame IoUs
    iou = IoUAccumulator()
    for i in (0, 1, 3, 4):
        item = ds[i]
        iou.update((item["target"][1] > 0.5).long(), item["lumen_target"])
    assert res["lumen_iou"] == iou.compute()["lumen_iou"] and res["mean_iou"] == iou.compute()["mean_iou"]
    counts = ("lumen_tp", "lumen_fp", "lumen_fn", "lumen_tn")
    assert sum(r[c] for r in rows for c in counts) == 4 * 31 * 32  # image row 0 is unlabelled
    assert 0 < res["lumen_iou"] < 1
    # a table with no frames gives only the count; a column missing in one batch is padded
    assert FrameValues().summary() == {"n_frames": 0}
    t = FrameValues()
    t.add({"scale": [1.0]}, [0])
    t.add({}, [1])
    assert t.rows() == [{"dataset_index": 0, "scale": 1.0}, {"dataset_index": 1, "scale": None}]
    with pytest.raises(ValueError, match="column scale has 2 values for 1 frames"):
        t.add({"scale": [1.0, 2.0]}, [2])
    # per-frame confusion against an explicit loop
    rng = np.random.default_rng(0)
    pred, gt = rng.integers(0, 3, (4, 5, 6)), rng.integers(-1, 3, (4, 5, 6))
    c = confusion_counts(pred, gt, num_classes=3)
    for b in range(4):
        for i in range(3):
            for j in range(3):
                assert c[b, i, j] == np.sum((gt[b] == i) & (pred[b] == j))


def test_scale_std_is_the_spread_of_ratio_over_median_as_monodepth2():
    from softennet.metric_registry import METRICS
    from softennet.evaluation.metrics import FrameValues

    def spread(scales):
        frames = FrameValues()
        frames.add({"scale": list(scales)}, range(len(scales)))
        return frames.reduce(METRICS["scale_std"]), frames.reduce(METRICS["scale_median"])

    ratios = [0.5, 1.0, 2.0, None]  # a frame without depth has no ratio
    std, median = spread(ratios)
    # Monodepth2: np.std(ratios / np.median(ratios)), population std
    assert median == 1.0 and std == pytest.approx(np.std([0.5, 1.0, 2.0]), rel=1e-12)
    # relative to the median, so the same spread at another scale; the plain std would double
    assert spread([1.0, 2.0, 4.0])[0] == pytest.approx(std, rel=1e-12)
    assert np.std([1.0, 2.0, 4.0]) == pytest.approx(2 * std)
    assert "median" in METRICS["scale_std"].description
