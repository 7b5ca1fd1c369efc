"""softennet predict: outputs, size mapping, lumen centre and steering, video, torch-free, bad input.

The model here is a hand-built ONNX graph with SoftEnNet's interface (input ``image`` (N,3,H,W),
outputs ``depth`` (N,1,H,W) and ``lumen`` (N,2,H,W)) whose outputs are known in closed form:
lumen probability = the red channel, depth = 0.1 + 19.9 * green (cm). A frame painted with a red
rectangle therefore has an exact, known lumen mask. (The real exported SoftEnNet is run through
predict in tests/test_export.py.)
"""
from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper

from softennet.cli import main
from softennet.data.images import read_image, write_png
from softennet.deployment.predict import COLUMNS, lumen_centre, lumen_from_depth, predict, steering

H = W = 32


def make_model(path: Path, height: int = H, width: int = W, outputs=("depth", "lumen")) -> Path:
    """lumen = [1 - R, R], depth = 0.1 + 19.9 * G, as an opset-18 ONNX graph with dynamic batch."""
    inp = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, height, width])
    inits = [helper.make_tensor(n, TensorProto.INT64, [1], [v]) for n, v in
             (("c0", 0), ("c1", 1), ("c2", 2), ("ax", 1))]
    inits += [helper.make_tensor("one", TensorProto.FLOAT, [], [1.0]),
              helper.make_tensor("dmin", TensorProto.FLOAT, [], [0.1]),
              helper.make_tensor("drange", TensorProto.FLOAT, [], [19.9])]
    nodes = [
        helper.make_node("Slice", ["image", "c0", "c1", "ax"], ["red"]),
        helper.make_node("Slice", ["image", "c1", "c2", "ax"], ["green"]),
        helper.make_node("Sub", ["one", "red"], ["wall"]),
        helper.make_node("Concat", ["wall", "red"], ["lumen"], axis=1),
        helper.make_node("Mul", ["green", "drange"], ["g199"]),
        helper.make_node("Add", ["g199", "dmin"], ["depth"]),
    ]
    outs = {"depth": helper.make_tensor_value_info("depth", TensorProto.FLOAT, ["N", 1, height, width]),
            "lumen": helper.make_tensor_value_info("lumen", TensorProto.FLOAT, ["N", 2, height, width])}
    graph = helper.make_graph(nodes, "hand_made", [inp], [outs[o] for o in outputs], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.ir_version = 9
    for k, v in (("softennet.max_depth_cm", "20.0"), ("softennet.min_depth_cm", "0.1")):
        e = model.metadata_props.add()
        e.key, e.value = k, v
    onnx.checker.check_model(model)
    onnx.save_model(model, str(path))
    return path


def frame_with_rect(h: int, w: int, rows: slice | None, cols: slice | None, green: float = 0.5) -> np.ndarray:
    """uint8 (h, w, 3): red = 255 inside rows x cols (the lumen), green constant (the depth)."""
    img = np.zeros((h, w, 3), np.uint8)
    img[..., 1] = round(green * 255)
    img[..., 2] = 40
    if rows is not None:
        img[rows, cols, 0] = 255
    return img


def loop_centroid(mask: np.ndarray) -> tuple[float, float]:
    """Reference centroid (x, y) by an explicit loop over the pixels."""
    sx = sy = n = 0
    for y in range(mask.shape[0]):
        for x in range(mask.shape[1]):
            if mask[y, x]:
                sx += x
                sy += y
                n += 1
    return sx / n, sy / n


@pytest.fixture
def model(tmp_path):
    return make_model(tmp_path / "hand.onnx")


@pytest.fixture
def frames(tmp_path):
    d = tmp_path / "frames"
    d.mkdir()
    write_png(d / "f_0001.png", frame_with_rect(H, W, slice(4, 12), slice(18, 30), green=0.25))
    write_png(d / "f_0002.png", frame_with_rect(H, W, None, None))  # no lumen
    big = frame_with_rect(48, 80, slice(10, 30), slice(8, 40), green=0.75)  # another size (H != W)
    write_png(d / "f_0003.png", np.concatenate([big, np.full((48, 80, 1), 255, np.uint8)], axis=2))  # RGBA
    return d


def read_rows(out: Path) -> tuple[list[dict], list[dict], list[str]]:
    with open(out / "lumen.csv", newline="") as fh:
        reader = csv.DictReader(fh)
        rows = list(reader)
        header = reader.fieldnames
    lines = [json.loads(line) for line in (out / "lumen.jsonl").read_text().splitlines()]
    return rows, lines, header


def test_folder_outputs_bit_depths_and_centres(model, frames, tmp_path):
    out = tmp_path / "out"
    summary = predict(model, frames, out, exr=True, batch_size=2, progress=False)
    assert summary["frames"] == 3 and summary["frames_with_lumen"] == 2 and summary["fps"] > 0
    assert summary["inference_fps"] >= summary["fps"]
    rows, lines, header = read_rows(out)
    assert header == list(COLUMNS)
    assert [r["frame"] for r in rows] == ["f_0001", "f_0002", "f_0003"] == [j["frame"] for j in lines]
    sizes = {"f_0001": (H, W), "f_0002": (H, W), "f_0003": (48, 80)}
    for name, (h, w) in sizes.items():
        depth = read_image(out / "depth" / f"{name}.png")
        assert depth.dtype == np.uint16 and depth.shape == (h, w, 1)
        lumen = read_image(out / "lumen" / f"{name}.png")
        assert lumen.dtype == np.uint8 and lumen.shape == (h, w, 1) and set(np.unique(lumen)) <= {0, 255}
        ov = read_image(out / "overlay" / f"{name}.png")
        assert ov.dtype == np.uint8 and ov.shape == (h, w, 3)
        exr = read_image(out / "depth" / f"{name}.exr")
        assert exr.dtype == np.float32 and exr.shape == (h, w, 1)

    # same size: exact mask, exact depth, closed-form centre and steering
    lumen1 = read_image(out / "lumen" / "f_0001.png")[..., 0] > 0
    expect = np.zeros((H, W), bool)
    expect[4:12, 18:30] = True
    assert np.array_equal(lumen1, expect)
    exr1 = read_image(out / "depth" / "f_0001.exr")[..., 0]
    g = round(0.25 * 255) / 255.0
    np.testing.assert_allclose(exr1, 0.1 + 19.9 * g, rtol=1e-6)
    png1 = read_image(out / "depth" / "f_0001.png")[..., 0]
    assert np.all(png1 == round((0.1 + 19.9 * g) / 20.0 * 65280))  # SimCol3D: cm = code / 65280 * 20
    np.testing.assert_allclose(png1 / 65280 * 20, exr1, atol=0.5 * 20 / 65280 + 1e-6)  # decodes back
    j1 = lines[0]
    cx, cy = loop_centroid(expect)
    assert j1["lumen_found"] is True and j1["centre_x"] == pytest.approx(cx) and j1["centre_y"] == pytest.approx(cy)
    assert j1["area_px"] == 8 * 12 and j1["area_frac"] == pytest.approx(96 / (H * W))
    assert j1["confidence"] == pytest.approx(1.0)
    vx, vy = cx - (W - 1) / 2, cy - (H - 1) / 2
    assert j1["steer_x"] == pytest.approx(vx / math.hypot(vx, vy))
    assert j1["steer_y"] == pytest.approx(vy / math.hypot(vx, vy))
    assert j1["steer_angle_deg"] == pytest.approx(math.degrees(math.atan2(-vy, vx)))
    assert 0 < j1["steer_angle_deg"] < 90  # lumen up and to the right
    assert float(rows[0]["centre_x"]) == pytest.approx(cx, abs=1e-4) and rows[0]["lumen_found"] == "true"

    # no lumen: said explicitly, nulls in JSON, empty cells in CSV
    j2 = lines[1]
    assert j2["lumen_found"] is False and j2["area_px"] == 0
    for key in ("centre_x", "centre_y", "confidence", "steer_x", "steer_y", "steer_angle_deg"):
        assert j2[key] is None and rows[1][key] == ""
    assert rows[1]["lumen_found"] == "false"

    # another size: resized to 32x32 for the model, mapped back to 48x80 in the frame's own pixels
    j3 = lines[2]
    assert (j3["width"], j3["height"]) == (80, 48)
    ref = np.zeros((48, 80), bool)
    ref[10:30, 8:40] = True
    rx, ry = loop_centroid(ref)
    assert j3["centre_x"] == pytest.approx(rx, abs=0.75) and j3["centre_y"] == pytest.approx(ry, abs=0.75)
    lumen3 = read_image(out / "lumen" / "f_0003.png")[..., 0] > 0
    iou = (lumen3 & ref).sum() / (lumen3 | ref).sum()
    assert iou > 0.85
    assert j3["area_px"] == pytest.approx(ref.sum(), rel=0.15)

    info = json.loads((out / "predict.json").read_text())
    assert info["depth_png"]["cm_per_code"] == 20.0 / 65280 and info["model_input_size"] == [H, W]


def test_lumen_centre_largest_region_against_loop():
    mask = np.zeros((40, 50), bool)
    mask[2:6, 3:7] = True  # 16 px
    mask[20:31, 30:45] = True  # 165 px, the largest
    mask[22, 29] = True  # diagonal neighbour counts (8-connectivity) ...
    mask[21, 29] = True
    prob = np.where(mask, 0.8, 0.1)
    prob[25, 35] = 0.95
    c = lumen_centre(mask, prob)
    region = np.zeros_like(mask)
    region[20:31, 30:45] = True
    region[22, 29] = region[21, 29] = True
    cx, cy = loop_centroid(region)
    assert c["lumen_found"] and c["regions"] == 2 and c["area_px"] == region.sum()
    assert c["centre_x"] == pytest.approx(cx) and c["centre_y"] == pytest.approx(cy)
    assert c["confidence"] == pytest.approx(prob[region].mean())
    empty = lumen_centre(np.zeros((4, 4), bool))
    assert empty["lumen_found"] is False and empty["centre_x"] is None and empty["steer_angle_deg"] is None


@pytest.mark.parametrize("x, y, angle, ux, uy", [
    (9.0, 2.0, 0.0, 1.0, 0.0),     # right of the centre (4, 2)
    (4.0, 0.0, 90.0, 0.0, -1.0),   # above: image y decreases, angle +90
    (0.0, 2.0, 180.0, -1.0, 0.0),  # left
    (4.0, 4.0, -90.0, 0.0, 1.0),   # below
    (3.0, 3.0, -135.0, -math.sqrt(0.5), math.sqrt(0.5)),  # down-left
])
def test_steering_convention(x, y, angle, ux, uy):
    s = steering(x, y, width=9, height=5)  # centre ((9-1)/2, (5-1)/2) = (4, 2)
    assert s["steer_angle_deg"] == pytest.approx(angle)
    assert (s["steer_x"], s["steer_y"]) == (pytest.approx(ux), pytest.approx(uy))
    assert s["offset_px"] == pytest.approx(math.hypot(x - 4, y - 2))
    assert steering(4.0, 2.0, 9, 5) == {"steer_x": 0.0, "steer_y": 0.0, "steer_angle_deg": None, "offset_px": 0.0}


def test_lumen_from_depth_matches_percentile_loop():
    rng = np.random.default_rng(3)
    depth = rng.random((16, 16)) * 20
    depth[0, :4] = 0  # invalid pixels are ignored
    mask = lumen_from_depth(depth)
    valid = sorted(v for v in depth.ravel() if v > 0)
    pos = 0.95 * (len(valid) - 1)  # linear-interpolated percentile, by hand
    lo = int(math.floor(pos))
    thr = valid[lo] + (valid[min(lo + 1, len(valid) - 1)] - valid[lo]) * (pos - lo)
    assert np.array_equal(mask, (depth >= thr) & (depth > 0))
    assert mask.sum() == sum(v >= thr for v in valid)


def test_reference_depth_gives_centre_error(model, tmp_path):
    frames, depths = tmp_path / "fr", tmp_path / "dp"
    frames.mkdir()
    depths.mkdir()
    write_png(frames / "FrameBuffer_0007.png", frame_with_rect(H, W, slice(10, 20), slice(2, 12)))
    write_png(frames / "Depth_0007.png", np.zeros((H, W, 1), np.uint16))  # a data-set folder: not a frame
    gt = np.full((H, W, 1), 1000, np.uint16)
    gt[12:22, 2:12] = 60000  # ground-truth lumen two rows lower than the predicted one
    write_png(depths / "Depth_0007.png", gt)
    write_png(frames / "FrameBuffer_0008.png", frame_with_rect(H, W, None, None))  # model: no lumen
    write_png(depths / "Depth_0008.png", gt)  # ground truth: lumen -> a miss
    summary = predict(model, frames, tmp_path / "out", reference_depth=depths, progress=False)
    _, lines, header = read_rows(tmp_path / "out")
    assert [j["frame"] for j in lines] == ["FrameBuffer_0007", "FrameBuffer_0008"]
    assert lines[1]["gt_lumen_found"] is True and lines[1]["centre_error_px"] is None
    assert header[-4:] == ["gt_lumen_found", "gt_centre_x", "gt_centre_y", "centre_error_px"]
    assert lines[0]["gt_centre_y"] == pytest.approx(16.5) and lines[0]["centre_error_px"] == pytest.approx(2.0)
    assert summary["reference"]["median_centre_error_px"] == pytest.approx(2.0)
    assert summary["reference"]["frames_compared"] == 1
    assert summary["reference"]["frames_missed"] == 1 and summary["reference"]["frames_spurious"] == 0


def test_video_input(model, tmp_path):
    imageio_ffmpeg = pytest.importorskip("imageio_ffmpeg")
    video = tmp_path / "clip.mp4"
    writer = imageio_ffmpeg.write_frames(str(video), (W, H), fps=5, quality=10, macro_block_size=16)
    writer.send(None)
    shown = []
    for i in range(3):
        frame = frame_with_rect(H, W, slice(8, 24), slice(2 + 4 * i, 14 + 4 * i))
        shown.append(frame)
        writer.send(np.ascontiguousarray(frame))
    writer.close()
    out = tmp_path / "out"
    summary = predict(model, video, out, progress=False)
    assert summary["frames"] == 3 and summary["input_kind"] == "video"
    _, lines, _ = read_rows(out)
    assert [j["frame"] for j in lines] == ["frame_000000", "frame_000001", "frame_000002"]
    for i, j in enumerate(lines):  # lossy codec: the centre within a pixel of the painted rectangle's
        assert j["lumen_found"]
        assert j["centre_x"] == pytest.approx(7.5 + 4 * i, abs=1.0) and j["centre_y"] == pytest.approx(15.5, abs=1.0)
        assert (out / "overlay" / f"{j['frame']}.png").is_file()


def test_cli_imports_no_torch(model, frames, tmp_path):
    out = tmp_path / "out"
    code = (
        "import sys\n"
        "from softennet.cli import main\n"
        f"rc = main(['predict', {str(model)!r}, {str(frames)!r}, '--out', {str(out)!r}, '--quiet'])\n"
        "assert rc == 0, rc\n"
        "print('TORCH' if 'torch' in sys.modules else 'NO_TORCH')\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip().splitlines()[-1] == "NO_TORCH"
    assert (out / "lumen.csv").is_file() and len((out / "lumen.jsonl").read_text().splitlines()) == 3


def test_bad_inputs_name_the_file(model, frames, tmp_path, capsys):
    out = tmp_path / "out"
    not_onnx = tmp_path / "model.onnx"
    not_onnx.write_text("this is not a protobuf")
    assert main(["predict", str(not_onnx), str(frames), "--out", str(out), "--quiet"]) == 2
    assert f"{not_onnx}: not a valid ONNX model" in capsys.readouterr().err

    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["predict", str(model), str(empty), "--out", str(out), "--quiet"]) == 2
    assert f"{empty}: no frames found" in capsys.readouterr().err

    grey_dir = tmp_path / "grey"
    grey_dir.mkdir()
    write_png(grey_dir / "g.png", np.zeros((H, W, 1), np.uint8))
    assert main(["predict", str(model), str(grey_dir), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert str(grey_dir / "g.png") in err and "(3 or 4 channels), got 1 channel" in err

    broken_dir = tmp_path / "broken"
    broken_dir.mkdir()
    (broken_dir / "b.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    assert main(["predict", str(model), str(broken_dir), "--out", str(out), "--quiet"]) == 2
    assert f"{broken_dir / 'b.png'}: unreadable frame" in capsys.readouterr().err
    assert not list(out.glob("*.tmp")) and not (out / "lumen.csv").exists()  # nothing half-written

    missing = tmp_path / "nope"
    assert main(["predict", str(model), str(missing), "--out", str(out), "--quiet"]) == 2
    assert f"{missing}: input not found" in capsys.readouterr().err


def test_depth_only_model_derives_lumen_from_depth(tmp_path):
    model = make_model(tmp_path / "depth_only.onnx", outputs=("depth",))
    d = tmp_path / "fr"
    d.mkdir()
    img = frame_with_rect(H, W, None, None, green=0.1)
    img[20:26, 4:14, 1] = 250  # far region: 60 of 1024 px, so the 95th percentile falls inside it
    write_png(d / "a.png", img)
    predict(model, d, tmp_path / "out", progress=False)
    _, lines, _ = read_rows(tmp_path / "out")
    assert lines[0]["lumen_found"] and lines[0]["confidence"] is None
    assert lines[0]["centre_x"] == pytest.approx(8.5) and lines[0]["centre_y"] == pytest.approx(22.5)
    assert lines[0]["area_px"] == 60 and (tmp_path / "out" / "lumen" / "a.png").is_file()


def test_pipelined_predict_keeps_order_and_reports_latency(model, tmp_path):
    d = tmp_path / "many"
    d.mkdir()
    centres = []
    for i in range(11):  # more frames than the queues hold; names sort naturally, not as strings
        col = 2 + 2 * i
        write_png(d / f"img_{i}.png", frame_with_rect(H, W, slice(8, 16), slice(col, col + 4)))
        centres.append(col + 1.5)
    out = tmp_path / "out"
    summary = predict(model, d, out, batch_size=3, queue_size=2, progress=False)
    _, lines, _ = read_rows(out)
    assert [j["frame"] for j in lines] == [f"img_{i}" for i in range(11)]
    assert [j["centre_x"] for j in lines] == pytest.approx(centres)
    info = json.loads((out / "predict.json").read_text())
    assert info == json.loads(json.dumps(summary))
    assert info["frames"] == 11 and info["written"] is True and info["batch_size"] == 3 and info["queue_size"] == 2
    lat, proc = info["latency_ms"], info["processing_ms"]
    assert lat["n"] == 11 and 0 < lat["p50"] <= lat["p95"] <= lat["max"]
    assert proc["p50"] <= lat["p50"] + 1e-9  # latency includes the wait in the decode queue
    assert info["inference_ms_per_batch"]["n"] == 4 and info["fps"] > 0
    assert "decoding" in info["latency_definition"] and info["queue_wait_ms"]["n"] == 11
    assert lat["p50"] >= info["decode_ms"]["p50"] > 0


def test_no_write_measures_without_per_frame_files(model, frames, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["predict", str(model), str(frames), "--out", str(out), "--no-write", "--quiet"])
    assert rc == 0
    assert sorted(p.name for p in out.iterdir()) == ["predict.json"]
    info = json.loads((out / "predict.json").read_text())
    assert info["written"] is False and info["frames"] == 3 and info["frames_with_lumen"] == 2
    assert info["latency_ms"]["p95"] >= info["latency_ms"]["p50"] > 0
    assert "latency per frame p50" in capsys.readouterr().out
    # without --out nothing is written at all; with writing on, --out is required
    assert main(["predict", str(model), str(frames), "--no-write", "--quiet", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 3
    assert main(["predict", str(model), str(frames), "--quiet"]) == 2
    assert "--out" in capsys.readouterr().err


def test_frame_prediction_is_pure_and_maps_back_to_the_frame():
    from softennet.deployment.predict import frame_prediction

    frame = np.zeros((8, 12, 3), np.float32)
    prob = np.zeros((4, 6), np.float32)
    prob[1:3, 3:5] = 0.9  # lumen in the model's 4x6 output: rows 2..5, cols 6..9 of the 8x12 frame
    depth = np.full((4, 6), 5.0, np.float32)
    pred = frame_prediction(7, "f", "src", frame, depth, prob)
    assert pred.index == 7 and pred.depth.shape == (8, 12) and pred.mask.shape == (8, 12)
    np.testing.assert_allclose(pred.depth, 5.0, rtol=1e-6)
    assert pred.row["lumen_found"] and (pred.row["width"], pred.row["height"]) == (12, 8)
    assert pred.row["centre_x"] == pytest.approx(7.5, abs=0.3) and pred.row["centre_y"] == pytest.approx(3.5, abs=0.3)
    assert np.array_equal(frame, np.zeros((8, 12, 3), np.float32))  # inputs untouched
    with pytest.raises(ValueError, match="needs the depth or the lumen"):
        frame_prediction(0, "f", "src", frame, None, None)


def test_steering_from_the_principal_point():
    """With a principal point the vector starts there, not at the image centre: a lumen centred in the
    image but left of an off-centre principal point steers left."""
    from softennet.deployment.predict import steering_origin

    assert steering_origin(9, 5) == (4.0, 2.0) and steering_origin(9, 5, (6.5, 1.0)) == (6.5, 1.0)
    s = steering(4.0, 2.0, 9, 5, principal_point=(6.5, 2.0))
    assert s["steer_angle_deg"] == pytest.approx(180.0) and s["offset_px"] == pytest.approx(2.5)
    assert steering(6.5, 1.0, 9, 5, (6.5, 1.0))["steer_angle_deg"] is None


def test_predict_steers_from_the_given_principal_point(model, frames, tmp_path, capsys):
    from softennet.cli import main

    out = tmp_path / "out"
    pp = (20.0, 10.0)
    summary = predict(model, frames, out, progress=False, principal_point=pp)
    assert summary["steering_origin"] == {"x": 20.0, "y": 10.0, "source": "the camera's principal point (given)"}
    rows, lines, _ = read_rows(out)
    j1 = lines[0]
    vx, vy = j1["centre_x"] - pp[0], j1["centre_y"] - pp[1]
    assert j1["offset_px"] == pytest.approx(math.hypot(vx, vy))
    assert j1["steer_angle_deg"] == pytest.approx(math.degrees(math.atan2(-vy, vx)))
    # the overlay's white cross marks the principal point, not the image centre
    ov = read_image(out / "overlay" / "f_0001.png")
    assert tuple(ov[10, 19]) == (255, 255, 255) and tuple(ov[16, 15]) != (255, 255, 255)
    default = predict(model, frames, tmp_path / "plain", progress=False)
    assert default["steering_origin"]["source"].startswith("image centre")
    assert main(["predict", str(model), str(frames), "--out", str(tmp_path / "bad"),
                 "--principal-point", "nan", "3", "--quiet"]) == 2
    assert "--principal-point: expected two finite numbers" in capsys.readouterr().err


def test_a_second_call_into_the_same_folder_leaves_no_frame_of_the_first(model, frames, tmp_path):
    """The line files are replaced by each call; the per-frame images of frames the new call does not
    have (an earlier, longer input) are removed with them, and nothing else is touched."""
    out = tmp_path / "out"
    predict(model, frames, out, progress=False)
    (out / "notes.txt").write_text("mine")
    one = tmp_path / "one"
    one.mkdir()
    (one / "f_0002.png").write_bytes((frames / "f_0002.png").read_bytes())
    summary = predict(model, one, out, progress=False)
    assert summary["stale_files_removed"] == 2 * 3  # f_0001 and f_0003 in depth/, lumen/, overlay/
    for sub in ("depth", "lumen", "overlay"):
        assert sorted(p.name for p in (out / sub).iterdir()) == ["f_0002.png"]
    assert [r["frame"] for r in read_rows(out)[0]] == ["f_0002"]
    assert (out / "notes.txt").read_text() == "mine"


def test_predict_takes_the_principal_point_from_a_camera_file(model, frames, tmp_path, capsys):
    from softennet.cli import main

    cam = tmp_path / "cam.txt"
    cam.write_text("30 0 20.5\n0 30 9.25\n0 0 1\n")
    out = tmp_path / "out"
    assert main(["predict", str(model), str(frames), "--out", str(out), "--camera", str(cam), "--quiet"]) == 0
    info = json.loads((out / "predict.json").read_text())
    assert (info["steering_origin"]["x"], info["steering_origin"]["y"]) == (20.5, 9.25)
    capsys.readouterr()
    assert main(["predict", str(model), str(frames), "--out", str(out), "--camera", str(tmp_path / "none.txt"),
                 "--quiet"]) == 2
    assert "none.txt: file not found" in capsys.readouterr().err
    cam.write_text("1 2 3\n")
    assert main(["predict", str(model), str(frames), "--out", str(out), "--camera", str(cam), "--quiet"]) == 2
    assert "cam.txt: expected a 3x3 intrinsic matrix" in capsys.readouterr().err
    with pytest.raises(SystemExit):  # one origin or the other
        main(["predict", str(model), str(frames), "--camera", str(cam), "--principal-point", "1", "2"])
