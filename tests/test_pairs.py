"""PairDataset: splits, neighbours within runs, resizing, lumen labels, poses and flips."""
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from softennet.config import DataConfig
from softennet.data import images as I
from softennet.data import pairs as Pm
from softennet.data import readers as R
from softennet.errors import DataError, UserError
from softennet.geometry import cameras as C
from softennet.geometry import pose as P
from softennet.geometry.warp import view_synthesis

RNG = np.random.default_rng(0)


def _ucl_seq(root, name, ids, size=24):
    folder = root / f"C_{name}_resized"
    for i in ids:
        I.write_png(folder / f"FrameBuffer_{i:04d}.png", RNG.integers(0, 256, (size, size, 4)).astype(np.uint8))
        I.write_png(folder / f"Depth_{i:04d}.png", RNG.integers(1, 256, (size, size, 1)).astype(np.uint8))


@pytest.fixture
def ucl(tmp_path):
    ids = [0, 1, 2, 3, 4, 10, 11, 12, 13]
    for name in ("T1_L1_1", "T1_L2_5", "T1_L3_2", "T3_L3_3"):
        _ucl_seq(tmp_path, name, ids)
    return tmp_path


def _simcol(root, names, n=6, size=40, cx=None):
    """SimCol3D-layout sequences with smooth poses (camera-to-world, Unity frame)."""
    cx = (size - 1) / 2 if cx is None else cx
    (root / "cam.txt").write_text(f"{size / 2} 0 {cx} 0 {size / 2} {(size - 1) / 2} 0 0 1")
    for name in names:
        folder = root / f"Frames_{name}"
        for i in range(n):
            I.write_png(folder / f"FrameBuffer_{i:04d}.png", RNG.integers(0, 256, (size, size, 3)).astype(np.uint8))
            I.write_png(folder / f"Depth_{i:04d}.png", RNG.integers(1, 65280, (size, size, 1)).astype(np.uint16))
        pos = np.array([[0.1 * i, 0.05 * i, 0.5 * i] for i in range(n)])
        ang = 0.05 * np.arange(n)
        quats = np.stack([np.zeros(n), np.sin(ang / 2), np.zeros(n), np.cos(ang / 2)], 1)  # about y
        np.savetxt(root / f"SavedPosition_{name}.txt", pos)
        np.savetxt(root / f"SavedRotationQuaternion_{name}.txt", quats)


def _cfg(root, dataset, **kw):
    return DataConfig(dataset=dataset, root=str(root), height=32, width=32, **kw)


# ----------------------------------------------------------------------------------- pure helpers


def test_percentile_and_lumen_against_numpy():
    gen = torch.Generator().manual_seed(0)
    vals = torch.rand(1001, generator=gen) * 20
    for q in (0.0, 37.5, 95.0, 100.0):
        assert Pm.percentile(vals, q).item() == pytest.approx(np.percentile(vals.numpy().astype(np.float64), q))
    depth = torch.rand(16, 16, generator=gen) * 20
    depth[0, :5] = 0  # unknown
    lumen = Pm.lumen_from_depth(depth)
    valid = depth.numpy() > 1e-3
    thr = np.percentile(depth.numpy()[valid].astype(np.float64), 95)
    for (i, j), d in np.ndenumerate(depth.numpy()):  # explicit loop reference
        assert lumen[i, j].item() == (-1 if not valid[i, j] else int(d >= thr))
    assert 0.04 < (lumen == 1).double().mean() < 0.06
    assert (Pm.lumen_from_depth(torch.zeros(4, 4)) == -1).all()


def test_evenly_spaced():
    assert Pm.evenly_spaced(10, 3).tolist() == [0, 3, 6]
    assert Pm.evenly_spaced(4, None).tolist() == [0, 1, 2, 3]
    assert Pm.evenly_spaced(4, 9).tolist() == [0, 1, 2, 3]


def test_pair_items_stay_within_runs():
    seq = R.Sequence("s", [], [], None, np.zeros(6), (1, 1), runs=[[0, 1, 2, 3], [4, 5], [6]])
    assert Pm.pair_items([seq], "train", 1) == [(0, 1, (0, 2)), (0, 2, (1, 3))]
    assert Pm.pair_items([seq], "test", 1) == [(0, 0, (1,)), (0, 1, (0, 2)), (0, 2, (1, 3)), (0, 3, (2,)),
                                               (0, 4, (5,)), (0, 5, (4,))]
    assert Pm.pair_items([seq], "test", 2) == [(0, 0, (2,)), (0, 1, (3,)), (0, 2, (0,)), (0, 3, (1,))]


# ----------------------------------------------------------------------------------- UCL 2019


def test_ucl_split_pairs_and_resize(ucl):
    ds = Pm.build_datasets(_cfg(ucl, "ucl2019", hflip=False))
    assert [s.name for s in ds["test"].sequences] == ["T1_L3_2"]
    assert [s.name for s in ds["val"].sequences] == ["T1_L2_5"]
    assert [s.name for s in ds["train"].sequences] == ["T1_L1_1", "T3_L3_3"]
    # train/val drop the first and last frame of each run (runs 0-4 and 10-13): 3 + 2 targets
    assert len(ds["train"]) == 10 and len(ds["val"]) == 5 and len(ds["test"]) == 9
    train = ds["train"]
    sides = []
    for e in (0, 1):
        train.set_epoch(e)
        for i in range(len(train)):
            seq, t, s = train.pair(i)
            assert abs(seq.frame_ids[t] - seq.frame_ids[s]) == 1  # never across 4 -> 10
            sides.append(seq.frame_ids[s] - seq.frame_ids[t])
    assert sides[:10] == [-1, 1] * 5 and sides[10:] == [1, -1] * 5  # alternates, and flips with the epoch
    item = train[0]
    assert item["target"].shape == (3, 32, 32) and item["depth_target"].shape == (1, 32, 32)
    assert item["lumen_target"].dtype == torch.int64 and item["lumen_target"].shape == (32, 32)
    assert bool(item["has_depth"]) and not bool(item["has_pose"])
    torch.testing.assert_close(item["T_t2s"], torch.eye(4))
    # 90 deg pinhole at 24 px -> 32 px
    torch.testing.assert_close(item["cam"], torch.tensor([16.0, 16.0, 15.5, 15.5, 0.0, 0.0]))
    seq, t, s = train.pair(0)
    ref = F.interpolate(torch.from_numpy(R.load_frame(seq, t)).permute(2, 0, 1)[None], size=(32, 32),
                        mode="bilinear", align_corners=False, antialias=True)[0]
    torch.testing.assert_close(item["target"], ref)
    raw = R.load_depth(seq, t)
    assert set(np.unique(item["depth_target"].numpy())) <= set(np.unique(raw))  # nearest: no mixing
    torch.testing.assert_close(item["lumen_target"], Pm.lumen_from_depth(item["depth_target"][0]))


def test_caps_are_evenly_spaced(ucl):
    full = Pm.build_datasets(_cfg(ucl, "ucl2019"))
    capped = Pm.build_datasets(_cfg(ucl, "ucl2019", max_train_pairs=4, max_eval_frames=3))
    assert len(capped["train"]) == 4 and len(capped["test"]) == 3
    assert capped["train"].items == [full["train"].items[i] for i in (0, 2, 5, 7)]
    assert capped["test"].items == [full["test"].items[i] for i in (0, 3, 6)]


def test_explicit_split_and_errors(ucl):
    ds = Pm.build_datasets(_cfg(ucl, "ucl2019", val_sequences=["T3_L3_3"], test_sequences=["T1_L1_1"]))
    assert [s.name for s in ds["train"].sequences] == ["T1_L2_5", "T1_L3_2"]
    with pytest.raises(UserError, match=r"data.val_sequences: unknown sequences \['T9_L9_9'\]"):
        Pm.build_datasets(_cfg(ucl, "ucl2019", val_sequences=["T9_L9_9"]))
    with pytest.raises(UserError, match="in both val and test"):
        Pm.build_datasets(_cfg(ucl, "ucl2019", val_sequences=["T1_L1_1"], test_sequences=["T1_L1_1"]))
    with pytest.raises(UserError, match="data.root: required"):
        Pm.build_datasets(DataConfig(dataset="ucl2019"))
    with pytest.raises(DataError, match="train split has no pairs"):
        Pm.build_datasets(_cfg(ucl, "ucl2019", val_sequences=[], test_sequences=["T1_L1_1", "T1_L2_5", "T1_L3_2",
                                                                                "T3_L3_3"]))


# ----------------------------------------------------------------------------------- SimCol3D / phantom


def test_simcol_default_split_and_gt_pose(tmp_path):
    _simcol(tmp_path, ["S1", "S2", "S3", "S4"])
    ds = Pm.build_datasets(_cfg(tmp_path, "simcol3d", hflip=False))
    assert [s.name for s in ds["train"].sequences] == ["S1", "S2"]
    assert [s.name for s in ds["val"].sequences] == ["S3"] and [s.name for s in ds["test"].sequences] == ["S4"]
    train = ds["train"]
    for i in (0, 1, 5):
        item = train[i]
        seq, t, s = train.pair(i)
        expected = np.linalg.inv(seq.poses[s]) @ seq.poses[t]
        np.testing.assert_allclose(item["T_t2s"].numpy(), expected, atol=1e-5)
        assert bool(item["has_pose"])
        assert bool(item["source_after"]) == (seq.frame_ids[s] > seq.frame_ids[t])
        # depth codes / 65280 * 20 cm, resized 40 -> 32
        assert 0 < item["depth_target"].max() <= 20
    # both sources of a target give mutually inverse relative poses
    seq = train.sequences[0]
    P_ = seq.poses
    np.testing.assert_allclose((np.linalg.inv(P_[2]) @ P_[3]) @ (np.linalg.inv(P_[3]) @ P_[2]), np.eye(4), atol=1e-9)
    # frame step 2
    ds2 = Pm.build_datasets(_cfg(tmp_path, "simcol3d", frame_step=2))
    seq, t, s = ds2["train"].pair(0)
    assert abs(seq.frame_ids[t] - seq.frame_ids[s]) == 2
    # half the items of an epoch look each way, and each item swaps side the next epoch
    sides = [bool(train[i]["source_after"]) for i in range(len(train))]
    assert 0 < sum(sides) < len(sides)
    train.set_epoch(1)
    assert [bool(train[i]["source_after"]) for i in range(len(train))] == [not a for a in sides]


def test_phantom_manifest_splits_and_no_flip_for_double_sphere(tmp_path):
    _simcol(tmp_path, ["A", "B", "C"], n=5, size=32)
    man = {"camera": "double_sphere", "xi": 0.4, "alpha": 0.55, "size": 32, "sequences": ["A", "B", "C"],
           "splits": {"train": ["C", "A"], "val": ["B"], "test": []}}
    (tmp_path / "manifest.json").write_text(json.dumps(man))
    ds = Pm.build_datasets(_cfg(tmp_path, "phantom", hflip=True))
    assert [s.name for s in ds["train"].sequences] == ["C", "A"] and len(ds["test"]) == 0
    train = ds["train"]
    assert train.camera_model == "double_sphere"
    assert not any(train.will_flip(i) for i in range(len(train)))
    torch.testing.assert_close(train[0]["cam"][4:], torch.tensor([0.4, 0.55]))
    # a manifest may share sequences between splits (the phantom's smoke sets); explicit lists may not
    man["splits"] = {"train": ["A"], "val": ["A"], "test": ["A"]}
    (tmp_path / "manifest.json").write_text(json.dumps(man))
    ds = Pm.build_datasets(_cfg(tmp_path, "phantom"))
    assert [s.name for s in ds["val"].sequences] == [s.name for s in ds["test"].sequences] == ["A"]
    assert len(ds["test"]) == 5 and len(ds["val"]) == 3


# ----------------------------------------------------------------------------------- flips


def test_flips_consistent_and_deterministic(tmp_path):
    _simcol(tmp_path, ["S1", "S2", "S3", "S4"], n=12)
    plain = Pm.build_datasets(_cfg(tmp_path, "simcol3d", hflip=False), seed=3)["train"]
    flip = Pm.build_datasets(_cfg(tmp_path, "simcol3d", hflip=True), seed=3)["train"]
    again = Pm.build_datasets(_cfg(tmp_path, "simcol3d", hflip=True), seed=3)["train"]
    other = Pm.build_datasets(_cfg(tmp_path, "simcol3d", hflip=True), seed=4)["train"]
    n = len(flip)
    drawn = [flip.will_flip(i) for i in range(n)]
    assert drawn == [again.will_flip(i) for i in range(n)]
    assert drawn != [other.will_flip(i) for i in range(n)]
    assert 0.25 < np.mean(drawn) < 0.75
    flip.set_epoch(1)
    assert drawn != [flip.will_flip(i) for i in range(n)]
    flip.set_epoch(0)
    S = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    i = drawn.index(True)
    a, b = plain[i], flip[i]
    for key in ("target", "source", "depth_target", "depth_source", "lumen_target", "lumen_source"):
        torch.testing.assert_close(b[key], a[key].flip(-1))
    torch.testing.assert_close(b["T_t2s"], S @ a["T_t2s"] @ S)
    torch.testing.assert_close(b["cam"], a["cam"])  # centred: unchanged
    j = drawn.index(False)
    torch.testing.assert_close(flip[j]["target"], plain[j]["target"])
    # no flips outside training, nor for an off-centre principal point
    val = Pm.build_datasets(_cfg(tmp_path, "simcol3d", hflip=True))["val"]
    assert not any(val.will_flip(k) for k in range(len(val)))


def test_off_centre_principal_point_never_flips(tmp_path):
    _simcol(tmp_path, ["S1", "S2", "S3"], n=12, cx=25.0)
    train = Pm.build_datasets(_cfg(tmp_path, "simcol3d", hflip=True))["train"]
    assert not any(train.will_flip(i) for i in range(len(train)))


def test_flip_rule():
    """Only a centred pinhole is mirrored: never a double sphere, never an off-centre principal point."""
    W = 40
    centred = [20.0, 20.0, (W - 1) / 2, 10.0, 0.0, 0.0]
    assert Pm.flip_allowed("pinhole", centred, W)
    assert Pm.flip_allowed("pinhole", [20, 20, W / 2, 3, 0, 0], W)  # the cx = W/2 convention
    assert Pm.flip_allowed("pinhole", [20, 20, 19.5, 30.0, 0, 0], W)  # cy does not matter to a left-right mirror
    assert not Pm.flip_allowed("pinhole", [20, 20, (W - 1) / 2 + 0.52, 10, 0, 0], W)
    assert not Pm.flip_allowed("pinhole", [20, 20, (W - 1) / 2 - 0.52, 10, 0, 0], W)
    assert not Pm.flip_allowed("double_sphere", [20, 20, (W - 1) / 2, 10, 0.4, 0.55], W)  # even when centred
    assert not Pm.flip_allowed("double_sphere", [20, 20, 25.0, 10, 0.4, 0.55], W)


def test_frames_with_off_centre_or_double_sphere_camera_never_flip(tmp_path):
    for name in ("a", "b", "c"):
        for i in range(8):
            I.write_png(tmp_path / name / f"{i}.png", RNG.integers(0, 256, (20, 30, 3)).astype(np.uint8))
    cams = {"centred pinhole": ({"fx": 15, "fy": 15, "cx": 14.5, "cy": 9.5}, True),
            "off-centre pinhole": ({"fx": 15, "fy": 15, "cx": 17.0, "cy": 9.5}, False),
            "centred double sphere": ({"model": "double_sphere", "fx": 15, "fy": 15, "cx": 14.5, "cy": 9.5,
                                       "xi": 0.3, "alpha": 0.5}, False),
            "off-centre double sphere": ({"model": "double_sphere", "fx": 15, "fy": 15, "cx": 12.0, "cy": 11.0,
                                          "xi": 0.3, "alpha": 0.5}, False)}
    for what, (camera, flips) in cams.items():
        train = Pm.build_datasets(_cfg(tmp_path, "frames", hflip=True, camera=camera), seed=1)["train"]
        drawn = []
        for epoch in range(3):
            train.set_epoch(epoch)
            drawn += [train.will_flip(i) for i in range(len(train))]
            cx = {float(train[i]["cam"][2]) for i in range(len(train))}
            assert len(cx) == 1 or flips, what  # a mirrored off-centre camera would show a second cx
        assert any(drawn) == flips, what


def test_hidden_labels_leave_the_truth_to_the_test_split(tmp_path):
    _simcol(tmp_path, ["S1", "S2", "S3"], n=6)
    shown = Pm.build_datasets(_cfg(tmp_path, "simcol3d", hflip=False))
    hidden = Pm.build_datasets(_cfg(tmp_path, "simcol3d", hflip=False, train_labels="none"))
    for split in ("train", "val"):
        assert len(hidden[split]) == len(shown[split]) > 0
        for i in range(len(hidden[split])):
            item, truth = hidden[split][i], shown[split][i]
            assert bool(truth["has_depth"]) and bool(truth["has_pose"])
            assert not bool(item["has_depth"]) and not bool(item["has_pose"])
            assert (item["lumen_target"] == -1).all() and (item["lumen_source"] == -1).all()
            assert item["depth_target"].abs().sum() == 0 and item["depth_source"].abs().sum() == 0
            torch.testing.assert_close(item["T_t2s"], torch.eye(4))
            for key in ("target", "source", "cam"):  # the frames themselves are unchanged
                torch.testing.assert_close(item[key], truth[key])
    assert len(hidden["test"]) == len(shown["test"]) > 0
    for i in range(len(hidden["test"])):
        item, truth = hidden["test"][i], shown["test"][i]
        assert bool(item["has_depth"]) and bool(item["has_pose"])
        for key in ("depth_target", "lumen_target", "T_t2s"):
            torch.testing.assert_close(item[key], truth[key])


def test_flip_is_a_geometric_mirror():
    """Warping mirrored inputs with S T S gives the mirrored warp (the reason the pose is conjugated)."""
    H = W = 32
    cam = C.make_cam(16.0, 16.0, (W - 1) / 2, (H - 1) / 2)
    gen = torch.Generator().manual_seed(0)
    src = torch.rand(1, 3, H, W, generator=gen)
    yy, xx = torch.meshgrid(torch.arange(H), torch.arange(W), indexing="ij")
    depth = (5 + 0.1 * xx + 0.05 * yy).float()[None, None]  # asymmetric surface
    T = P.pose_vec_to_matrix(torch.tensor([[0.02, 0.05, -0.01]]), torch.tensor([[0.3, 0.1, 0.2]]))
    S = torch.diag(torch.tensor([-1.0, 1.0, 1.0, 1.0]))
    a = view_synthesis(src, depth, T, cam, "pinhole")
    b = view_synthesis(src.flip(-1), depth.flip(-1), S @ T @ S, cam, "pinhole")
    torch.testing.assert_close(b["mask"], a["mask"].flip(-1))
    m = a["mask"].flip(-1).bool().expand_as(b["image"])
    torch.testing.assert_close(b["image"][m], a["image"].flip(-1)[m], atol=1e-5, rtol=0)
    torch.testing.assert_close(b["depth_in_source"], a["depth_in_source"].flip(-1), atol=1e-5, rtol=0)


# ----------------------------------------------------------------------------------- frames, batching


def test_frames_without_depth_and_collate(tmp_path):
    for name in ("a", "b", "c"):
        for i in range(4):
            I.write_png(tmp_path / name / f"{i}.png", RNG.integers(0, 256, (20, 30, 3)).astype(np.uint8))
    ds = Pm.build_datasets(_cfg(tmp_path, "frames", camera={"fx": 15, "fy": 15, "cx": 14.5, "cy": 9.5}))
    train = ds["train"]
    item = train[0]
    assert not bool(item["has_depth"]) and (item["lumen_target"] == -1).all()
    assert item["depth_target"].abs().sum() == 0
    batch = next(iter(torch.utils.data.DataLoader(train, batch_size=2)))
    assert batch["target"].shape == (2, 3, 32, 32) and batch["cam"].shape == (2, 6)
    assert batch["T_t2s"].shape == (2, 4, 4) and batch["has_depth"].shape == (2,)
    assert batch["index"].tolist() == [0, 1]
    with pytest.raises(IndexError):
        train[len(train)]


def test_frames_are_decoded_once_and_items_equal_the_uncached_ones(ucl, monkeypatch):
    calls = {"frame": 0, "depth": 0}
    real_frame, real_depth = R.load_frame, R.load_depth

    def count(kind, fn):
        def wrapped(*args, **kwargs):
            calls[kind] += 1
            return fn(*args, **kwargs)
        return wrapped

    monkeypatch.setattr(R, "load_frame", count("frame", real_frame))
    monkeypatch.setattr(R, "load_depth", count("depth", real_depth))
    cached = Pm.build_datasets(_cfg(ucl, "ucl2019"))["train"]
    uncached = Pm.build_datasets(_cfg(ucl, "ucl2019", frame_cache_mb=0))["train"]
    frames_used = {(si, pos) for si, t, srcs in cached.items for pos in (t, *srcs)}
    for epoch in (0, 1):  # both source sides and other flips: the same frames
        for ds in (cached, uncached):
            ds.set_epoch(epoch)
        for i in range(len(cached)):
            a, b = cached[i], uncached[i]
            for key, value in a.items():
                assert torch.equal(torch.as_tensor(value), torch.as_tensor(b[key])), (epoch, i, key)
    assert len(cached.frame_cache.frames) == len(frames_used)
    per_uncached_item = 2 * 2 * len(cached)  # two frames per item, two epochs
    assert calls["frame"] == len(frames_used) + per_uncached_item and calls["depth"] == calls["frame"]
    # an item is a copy: changing it leaves the cache (and the next item) as decoded
    item = cached[0]
    item["target"].zero_()
    item["lumen_target"].fill_(7)
    assert torch.equal(cached[0]["target"], uncached[0]["target"])
    assert torch.equal(cached[0]["lumen_target"], uncached[0]["lumen_target"])
    # preload (before DataLoader workers fork) decodes everything up front; items then read no file
    fresh = Pm.build_datasets(_cfg(ucl, "ucl2019"))["train"]
    fresh.preload()
    fresh.set_epoch(1)  # as uncached
    before = dict(calls)
    assert torch.equal(fresh[1]["source"], uncached[1]["source"]) and calls["frame"] == before["frame"] + 2


def test_frame_cache_keeps_to_its_budget():
    cache = Pm.FrameCache(budget_bytes=3 * 4 * 4 * 4 + 4 * 4 * 4 + 16)  # one 4x4 frame exactly
    img, depth, lumen = torch.rand(3, 4, 4), torch.rand(1, 4, 4), torch.ones(4, 4, dtype=torch.int64)
    cache.put((0, 0), img, depth, lumen, True)
    cache.put((0, 1), img, depth, lumen, True)
    assert list(cache.frames) == [(0, 0)] and cache.bytes == cache.budget_bytes
    assert cache.get((0, 0))[2].dtype == torch.int8 and cache.get((0, 1)) is None


# ----------------------------------------------------------------------------------- the phantom, end to end


def test_phantom_rendered_on_demand_is_geometrically_consistent(tmp_path):
    """data.root = None renders the phantom into the cache; GT depth + pose carry frame t into frame s."""
    from softennet.config import PhantomConfig

    cfg = DataConfig(dataset="phantom", cache_dir=str(tmp_path), height=32, width=32, hflip=False,
                     phantom=PhantomConfig(sequences=3, frames=5, size=32))
    ds = Pm.build_datasets(cfg)
    assert (len(ds["train"]), len(ds["val"]), len(ds["test"])) == (3, 3, 5)
    assert len(list(tmp_path.glob("*/manifest.json"))) == 1
    train = ds["train"]
    for i in range(len(train)):
        b = train[i]
        assert bool(b["has_pose"]) and bool(b["has_depth"])
        d_t, d_s = b["depth_target"][None], b["depth_source"][None]
        out = view_synthesis(d_s, d_t, b["T_t2s"][None], b["cam"][None], train.camera_model)
        # inside the view, off the 20 cm cap, and where all four bilinear neighbours in s are off it too
        m = out["mask"].bool() & (d_t > 0) & (d_t < 19.9) & (out["sample"]((d_s < 19.9).float()) > 0.999)
        assert m.float().mean() > 0.5
        rel = ((out["depth_in_source"] - out["sample"](d_s)).abs() / out["depth_in_source"])[m]
        unwarped = ((d_t - d_s).abs() / d_t.clamp_min(1e-3))[m]
        assert rel.median() < 4e-3 and rel.median() < 0.2 * unwarped.median(), (rel.median(), unwarped.median())


def test_ucl2019_split_reproduces_the_papers_frame_counts():
    """44 sequences x runs 0-79, 185-261, 294-500 -> 12,530 / 1,790 / 1,456 targets (docs/method.md#ucl-2019)."""
    ids = [*range(0, 80), *range(185, 262), *range(294, 501)]
    names = [f"T{t}_L{l}_{k}" for t in (1, 2, 3) for l in (1, 2, 3) for k in range(1, 6)]
    names.remove("T2_L1_4")
    seqs = [R.Sequence(n, [], [], None, np.zeros(6), (256, 256), runs=R.runs_from_ids(ids), frame_ids=ids)
            for n in names]
    assert len(seqs) == 44 and [len(r) for r in seqs[0].runs] == [80, 77, 207]
    split = Pm.split_sequences(seqs, DataConfig(dataset="ucl2019"), "ucl2019")
    counts = {k: len(Pm.pair_items(v, k, 1)) for k, v in split.items()}
    assert counts == {"train": 12530, "val": 1790, "test": 1456}
