"""softennet export: a real SoftEnNet (random weights, 64x64) from a hand-made run directory is
exported once per module (the ONNX export is the slow step), passes parity on real phantom test frames
and random inputs, and gets a card; a perturbed graph fails; predict's lumen centres on the export
equal those computed from PyTorch's outputs."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch
import yaml

from softennet.cli import main
from softennet.errors import UserError
from softennet.config import dump_yaml, load_config
from softennet.deployment.export import (CARD_JSON, CARD_MD, DEPTH_REL_TOL, MODEL_FILE, STACK_TRACE_KEY,
                                         compare_outputs, median_latency_ms, portable_stack_traces, select_run)
from softennet.paths import holds_absolute_path

METRICS = {"abs_rel": 0.31, "sq_rel": 1.2, "rmse": 2.5, "rmse_log": 0.4, "a1": 0.5, "a2": 0.7, "a3": 0.8,
           "lumen_iou": 0.42, "mean_iou": 0.66}


def tiny_config(cache: Path):
    return load_config("cpu", {
        "data.phantom": {"seed": 0, "sequences": 3, "frames": 6, "size": 64, "camera": "pinhole"},
        "data.cache_dir": str(cache), "data.max_eval_frames": 4, "device": "cpu"})


def make_run(run_dir: Path, cfg, write_checkpoint, seed: int = 0) -> None:
    """A run directory as train() leaves it: config.yaml, metrics.json, checkpoints/best.pt."""
    from softennet.nets.softennet import SoftEnNet

    torch.manual_seed(seed)
    net = SoftEnNet.from_config(cfg.model)
    net.set_alpha(0.5)  # guidance well away from 0, so PAC differs from a plain convolution
    write_checkpoint(run_dir, cfg, net, "best", epochs_completed=3, global_step=42)
    (run_dir / "metrics.json").write_text(json.dumps(METRICS))


@pytest.fixture(scope="module")
def exported(tmp_path_factory, write_checkpoint):
    torch.set_num_threads(1)
    root = tmp_path_factory.mktemp("export")
    cfg = tiny_config(root / "cache")
    run_dir = root / "runs" / "abc123"
    make_run(run_dir, cfg, write_checkpoint)
    out = root / "model"
    # the legacy exporter here for speed (about 3x faster); the default one is tested below (slow)
    rc = main(["export", "--run", str(run_dir), "--out", str(out), "--n-frames", "4", "--latency-repeats", "3",
               "--exporter", "torchscript", "--quiet"])
    return {"rc": rc, "cfg": cfg, "run_dir": run_dir, "out": out, "root": root}


def load_inference(run_dir: Path):
    from softennet.checkpoint import load_run
    from softennet.nets.softennet import InferenceModel

    return InferenceModel(load_run(run_dir, "best").model).eval()


def test_export_passes_parity_and_writes_card(exported):
    out = exported["out"]
    assert exported["rc"] == 0
    card = json.loads((out / CARD_JSON).read_text())
    assert card["verified"] is True and card["model_file"] == MODEL_FILE
    par = card["parity"]
    assert par["passed"] and set(par["sets"]) == {"real_frames", "random_b1", "random_b3"}
    assert par["sets"]["real_frames"]["n"] == 4 and "test split" in par["real_frames"]
    for s in par["sets"].values():
        assert s["depth_max_rel_err"] <= DEPTH_REL_TOL and s["lumen_argmax_agreement"] >= 0.999
        assert 0 <= s["depth_max_abs_err_cm"] < 1e-2
    assert card["source"]["run_id"] == "abc123" and card["source"]["checkpoint"]["global_step"] == 42
    assert card["source"]["checkpoint"]["epochs_completed"] == 3
    assert card["config"] == exported["cfg"].model_dump(mode="json")
    assert card["metrics"] == METRICS
    assert card["input"]["image"]["shape"] == ["N", 3, 64, 64]
    assert card["input"]["image"]["normalisation"]["mean"] == 0.45
    assert "SCALE-AMBIGUOUS" in card["outputs"]["depth"]["semantics"] and card["outputs"]["depth"]["units"] == "cm"
    lat = card["latency"]
    assert lat["batch"] == 1 and lat["torch_eager"]["repeats"] == 3
    assert lat["torch_eager"]["median_ms"] > 0 and lat["onnxruntime"]["median_ms"] > 0
    assert lat["speedup"] == pytest.approx(lat["torch_eager"]["median_ms"] / lat["onnxruntime"]["median_ms"])
    md = (out / CARD_MD).read_text()
    assert "**Status: VERIFIED**" in md and "abc123" in md and "| real_frames | 4 |" in md
    assert "(3 epochs completed, step 42)" in md
    assert not list(out.glob(".*tmp*"))


@pytest.mark.slow
def test_default_dynamo_export_passes_parity(exported, tmp_path):
    from softennet.deployment.export import export_run

    card = export_run(exported["run_dir"], tmp_path / "dyn", n_frames=2, latency_repeats=0)
    assert card["verified"] and card["exporter"] == "dynamo" and card["latency"] is None
    assert card["parity"]["overall"]["depth_max_rel_err"] <= DEPTH_REL_TOL
    model = onnx.load(str(tmp_path / "dyn" / MODEL_FILE))
    assert model.graph.input[0].type.tensor_type.shape.dim[0].dim_param
    assert {o.domain: o.version for o in model.opset_import}[""] == 18
    assert sum(n.op_type == "Col2Im" for n in model.graph.node) == 10  # PAC's scatter form, 5 levels x 2
    traces = [p.value for n in model.graph.node for p in n.metadata_props if p.key == STACK_TRACE_KEY]
    assert any('File "softennet/nets/encoder.py"' in t for t in traces)
    assert holds_absolute_path([p.value for n in model.graph.node for p in n.metadata_props]) == []
    from softennet.deployment.onnx_profile import profile_graph

    parts = set(profile_graph(tmp_path / "dyn" / MODEL_FILE, runs=1, warmup=1, threads=1)["by_part"])
    assert {f"{t} decoder L{i}" for t in ("depth", "lumen") for i in range(5)} <= parts
    assert {"depth encoder", "lumen encoder", "outputs"} | {f"pathways L{i}" for i in range(5)} <= parts


def test_graph_is_inference_only_with_dynamic_batch(exported):
    model = onnx.load(str(exported["out"] / MODEL_FILE))
    assert [o.name for o in model.graph.output] == ["depth", "lumen"]
    assert [i.name for i in model.graph.input] == ["image"]
    dims = model.graph.input[0].type.tensor_type.shape.dim
    assert dims[0].dim_param and [d.dim_value for d in dims[1:]] == [3, 64, 64]
    assert {o.domain: o.version for o in model.opset_import}[""] == 18
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["softennet.max_depth_cm"] == "20.0" and meta["softennet.run_id"] == "abc123"
    # no pose network: the graph's weights are the model's minus the pose decoder's
    net = load_inference(exported["run_dir"]).model
    n_pose = sum(p.numel() for p in net.pose_decoder.parameters())
    n_all = sum(p.numel() for p in net.parameters())
    n_graph = sum(int(np.prod(t.dims)) for t in model.graph.initializer)
    assert n_pose > 0 and abs(n_graph - (n_all - n_pose)) < 0.01 * n_all


def test_perturbed_graph_fails_parity(exported, tmp_path, capsys):
    # 2% multiplicative noise on every float weight of the graph (a corrupted or mis-converted file;
    # with random weights a single deep layer can be too weak to move the outputs past 1e-4)
    model = onnx.load(str(exported["out"] / MODEL_FILE))
    rng = np.random.default_rng(0)
    for init in model.graph.initializer:
        w = onnx.numpy_helper.to_array(init)
        if w.dtype == np.float32 and w.size > 1:
            w = w * (1 + 0.02 * rng.standard_normal(w.shape)).astype(np.float32)
            init.CopyFrom(onnx.numpy_helper.from_array(w, init.name))
    broken = tmp_path / "broken.onnx"
    onnx.save_model(model, str(broken))
    out = tmp_path / "out"
    rc = main(["export", "--run", str(exported["run_dir"]), "--out", str(out), "--onnx", str(broken),
               "--n-frames", "2", "--latency-repeats", "0", "--quiet"])
    assert rc == 1
    assert "parity: FAILED" in capsys.readouterr().out
    card = json.loads((out / CARD_JSON).read_text())
    assert card["verified"] is False and card["parity"]["passed"] is False
    assert card["parity"]["overall"]["depth_max_rel_err"] > DEPTH_REL_TOL
    assert "NOT VERIFIED" in (out / CARD_MD).read_text()


def test_graph_of_another_input_size_fails_parity_without_crashing(exported, tmp_path):
    from onnx import TensorProto, helper

    image = helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", 3, 32, 32])
    outs = [helper.make_tensor_value_info(n, TensorProto.FLOAT, ["N", c, 32, 32]) for n, c in (("depth", 1),
                                                                                              ("lumen", 2))]
    inits = [helper.make_tensor(n, TensorProto.INT64, [1], [v]) for n, v in (("a", 0), ("b", 1), ("c", 2), ("ax", 1))]
    nodes = [helper.make_node("Slice", ["image", "a", "b", "ax"], ["depth"]),
             helper.make_node("Slice", ["image", "b", "c", "ax"], ["g"]),
             helper.make_node("Concat", ["depth", "g"], ["lumen"], axis=1)]
    graph = helper.make_model(helper.make_graph(nodes, "small", [image], outs, initializer=inits),
                              opset_imports=[helper.make_opsetid("", 18)])
    graph.ir_version = 9
    small = tmp_path / "small.onnx"
    onnx.save_model(graph, str(small))
    out = tmp_path / "out"
    rc = main(["export", "--run", str(exported["run_dir"]), "--out", str(out), "--onnx", str(small),
               "--n-frames", "1", "--latency-repeats", "0", "--quiet"])
    assert rc == 1
    card = json.loads((out / CARD_JSON).read_text())
    assert not card["verified"] and all("error" in s for s in card["parity"]["sets"].values())
    assert "could not run the graph" in (out / CARD_MD).read_text()


def test_predict_on_export_matches_torch_centres(exported, tmp_path):
    from softennet.data.pairs import lumen_from_depth as lumen_from_depth_torch
    from softennet.data.pairs import load_sequences
    from softennet.deployment.predict import lumen_centre, lumen_from_depth, predict, read_frame, resize_image

    seqs, _, _, _ = load_sequences(exported["cfg"].data)
    seq = seqs[-1]
    frames_dir = Path(seq.frames[0]).parent
    depth_dir = Path(seq.depths[0]).parent
    out = tmp_path / "pred"
    summary = predict(exported["out"] / MODEL_FILE, frames_dir, out, batch_size=3, reference_depth=depth_dir,
                      progress=False)
    lines = [json.loads(x) for x in (out / "lumen.jsonl").read_text().splitlines()]
    assert summary["frames"] == len(seq.frames) == len(lines)
    model = load_inference(exported["run_dir"])
    for path, row in zip(seq.frames, lines):
        img = read_frame(Path(path))
        x = resize_image(img, 64, 64).transpose(2, 0, 1)[None]
        with torch.no_grad():
            _, lumen = model(torch.from_numpy(np.ascontiguousarray(x)))
        prob = resize_image(lumen[0, 1].numpy(), img.shape[0], img.shape[1])
        ref = lumen_centre(prob > 0.5, prob)
        assert row["lumen_found"] == ref["lumen_found"]
        if ref["lumen_found"]:
            assert math.hypot(row["centre_x"] - ref["centre_x"], row["centre_y"] - ref["centre_y"]) < 1e-3
            assert row["area_px"] == ref["area_px"]
    # ground-truth lumen: predict's numpy rule equals the training data's torch rule on phantom depth
    from softennet.data.readers import load_depth

    d = load_depth(seq, 0)
    np.testing.assert_array_equal(lumen_from_depth(d), lumen_from_depth_torch(torch.from_numpy(d)).numpy() == 1)
    assert summary["reference"]["frames_compared"] >= 1 and summary["reference"]["median_centre_error_px"] >= 0


def test_export_errors_name_the_file(exported, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "config.yaml").write_text(dump_yaml(exported["cfg"]))
    assert main(["export", "--run", str(run), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert f"{run / 'checkpoints' / 'best.pt'}: no such checkpoint" in capsys.readouterr().err
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not onnx at all")
    assert main(["export", "--run", str(exported["run_dir"]), "--out", str(tmp_path / "o"), "--onnx", str(junk),
                 "--quiet"]) == 2
    assert f"{junk}: not a valid ONNX model" in capsys.readouterr().err
    assert not (tmp_path / "o" / MODEL_FILE).exists()
    assert main(["export", "--out", str(tmp_path / "o")]) == 2
    assert "exactly one of the two" in capsys.readouterr().err


def test_select_run_follows_the_sweep_rule(exported, tmp_path):
    base = tmp_path / "base.yaml"
    base.write_text(dump_yaml(exported["cfg"]))
    spec = tmp_path / "mini.yaml"
    spec.write_text(yaml.safe_dump({
        "name": "mini", "base": "base.yaml", "store": str(tmp_path / "store"),
        "variants": [{"label": "a", "overrides": {"loss.w_depth": 0.4}},
                     {"label": "b", "overrides": {"loss.w_depth": 0.6}}],
        "select": {"metric": "abs_rel", "mode": "min"}}))
    from softennet.sweep.spec import load_sweeps

    (sweep,) = load_sweeps([spec])
    for v, abs_rel, iou in zip(sweep.variants, (0.2, 0.3), (0.5, 0.4)):
        d = tmp_path / "store" / v.id
        d.mkdir(parents=True)
        (d / "metrics.json").write_text(json.dumps({"abs_rel": abs_rel, "lumen_iou": iou}))
    run_dir, source = select_run([spec])
    assert run_dir.name == sweep.variants[0].id and source["label"] == "a"
    assert source["selection"] == {"metric": "abs_rel", "mode": "min", "value": 0.2}
    run_dir, source = select_run([spec], metric="abs_rel", mode="max")
    assert source["label"] == "b"


def test_compare_outputs_against_hand_values():
    ref_d = np.full((1, 1, 2, 2), 2.0, np.float32)
    got_d = ref_d.copy()
    got_d[0, 0, 1, 1] = 2.001
    ref_l = np.zeros((1, 2, 2, 2), np.float32)
    ref_l[:, 1] = [[0.9, 0.2], [0.7, 0.4]]
    ref_l[:, 0] = 1 - ref_l[:, 1]
    got_l = ref_l.copy()
    got_l[0, :, 0, 1] = [0.3, 0.7]  # one pixel of four flips its argmax
    s = compare_outputs({"depth": ref_d, "lumen": ref_l}, {"depth": got_d, "lumen": got_l})
    assert s["depth_max_abs_err_cm"] == pytest.approx(0.001, rel=1e-3)
    assert s["depth_max_rel_err"] == pytest.approx(0.0005, rel=1e-3)
    assert s["lumen_argmax_agreement"] == 0.75 and s["lumen_prob_max_abs_err"] == pytest.approx(0.5)
    nan = compare_outputs({"depth": ref_d}, {"depth": got_d * np.nan})
    assert nan["finite"] is False and nan["depth_max_rel_err"] is None


def test_median_latency_counts_calls():
    calls = []
    t = median_latency_ms(lambda: calls.append(1), repeats=5, warmup=2)
    assert len(calls) == 7 and t["repeats"] == 5 and t["min_ms"] <= t["median_ms"] <= t["max_ms"]


def test_int8_export_records_accuracy_and_tolerance(exported, tmp_path, capsys):
    from softennet.deployment.int8 import INT8_FILE, TOLERANCE
    from softennet.deployment.predict import OnnxModel

    out = tmp_path / "int8"
    args = ["export", "--run", str(exported["run_dir"]), "--out", str(out), "--onnx",
            str(exported["out"] / MODEL_FILE), "--precision", "int8", "--calibration-frames", "4",
            "--n-frames", "2", "--latency-repeats", "2"]
    assert main(args + ["--quiet"]) == 0
    assert "int8 (test split, fp32 -> int8)" in capsys.readouterr().out
    card = json.loads((out / CARD_JSON).read_text())
    q = card["int8"]
    assert card["verified"] and card["precision"] == "int8" and q["verified"] and q["model_file"] == INT8_FILE
    assert q["acceptance"]["tolerance"] == TOLERANCE and not q["acceptance"]["failed"]
    assert q["calibration_frames"] == 4 and "train split" in q["calibration"]
    for graph in ("fp32", "int8"):
        acc = q["accuracy"][graph]
        assert acc["n_frames"] == 4 and 0 < acc["abs_rel"] < 1 and acc["rmse"] > 0 and 0 <= acc["lumen_iou"] <= 1
    assert q["acceptance"]["deltas"]["abs_rel"] == pytest.approx(
        q["accuracy"]["int8"]["abs_rel"] - q["accuracy"]["fp32"]["abs_rel"])
    graph = onnx.load(str(out / INT8_FILE))
    ops = {n.op_type for n in graph.graph.node}
    assert {"QuantizeLinear", "DequantizeLinear", "Conv"} <= ops and q["quantize_nodes"] > 0
    assert {p.key: p.value for p in graph.metadata_props}["softennet.precision"] == "int8"
    lat = card["latency"]
    assert lat["onnxruntime_int8"]["p95_ms"] >= lat["onnxruntime_int8"]["p50_ms"] > 0 and lat["speedup_int8"] > 0
    md = (out / CARD_MD).read_text()
    assert "## int8 graph" in md and "| abs_rel |" in md and "worse by <= 0.005" in md
    assert OnnxModel.load(out / INT8_FILE).outputs == ("depth", "lumen")  # predict takes it
    # a tolerance no graph meets (int8 must beat fp32 by 1.0 abs_rel): not verified, exit 1
    assert main(args + ["--latency-repeats", "0", "--int8-tolerance", "abs_rel=-1", "--quiet"]) == 1
    card = json.loads((out / CARD_JSON).read_text())
    assert not card["verified"] and not card["int8"]["verified"] and card["int8"]["acceptance"]["failed"] == ["abs_rel"]
    assert card["parity"]["passed"] and "outside its accuracy tolerance" in (out / CARD_MD).read_text()
    assert "OUTSIDE the tolerance (abs_rel)" in capsys.readouterr().out


def test_int8_acceptance_against_hand_values():
    from softennet.deployment.int8 import accept

    fp32 = {"abs_rel": 0.20, "rmse": 2.0, "lumen_iou": 0.50, "centre_error_px": 3.0}
    ok = accept(fp32, {"abs_rel": 0.204, "rmse": 9.0, "lumen_iou": 0.495, "centre_error_px": 3.0})
    assert ok["accepted"] and ok["worse_by"]["abs_rel"] == pytest.approx(0.004)
    assert ok["worse_by"]["lumen_iou"] == pytest.approx(0.005)  # rmse is reported, not gated
    bad = accept(fp32, {"abs_rel": 0.206, "lumen_iou": 0.48})
    assert not bad["accepted"] and bad["failed"] == ["abs_rel", "lumen_iou"]
    assert accept(fp32, {"abs_rel": float("nan"), "lumen_iou": 0.5})["failed"] == ["abs_rel"]
    assert accept({"abs_rel": 0.2}, {"abs_rel": 0.2})["accepted"]  # a depth-only model: no IoU to compare
    assert accept(fp32, {"lumen_iou": 0.5})["failed"] == ["abs_rel"]  # the int8 graph lost an output
    with pytest.raises(UserError, match="unknown metric 'iou'"):
        accept(fp32, fp32, {"iou": 0.1})


def test_graph_accuracy_equals_pytorch_evaluation(exported):
    """The fp32 graph run by onnxruntime scores like PyTorch's evaluate on the same test split."""
    from softennet.data.pairs import PairDataset
    from softennet.deployment.graph_eval import graph_accuracy
    from softennet.evaluation.metrics import evaluate

    cfg = exported["cfg"]
    ours = graph_accuracy(exported["out"] / MODEL_FILE, cfg.data, batch_size=3)
    net = load_inference(exported["run_dir"]).model
    ref = evaluate(net, PairDataset(cfg.data, "test"), cfg.eval, "cpu")
    assert ours["n_frames"] == ref["n_frames"] == 4 and ours["n_depth_frames"] == ref["n_depth_frames"]
    for key in ("abs_rel", "rmse", "lumen_iou"):
        assert ours[key] == pytest.approx(ref[key], rel=1e-4, abs=1e-6), key


def test_profile_sums_nodes_by_operator_and_part(exported):
    from softennet.deployment.onnx_profile import profile_graph, profile_table

    prof = profile_graph(exported["out"] / MODEL_FILE, runs=2, warmup=1, threads=1)
    assert prof["input_shape"] == [1, 3, 64, 64] and prof["threads"] == 1 and prof["total_ms"] > 0
    assert sum(prof["by_op"].values()) == pytest.approx(prof["total_ms"])
    assert sum(prof["by_part"].values()) == pytest.approx(prof["total_ms"])
    parts = set(prof["by_part"])
    assert {"depth encoder", "lumen encoder", "outputs"} <= parts
    assert {f"pathways L{i}" for i in range(5)} <= parts and {f"decoders L{i}" for i in range(5)} <= parts
    assert "Conv" in prof["by_op"] and prof["nodes"]["Conv"] >= 40
    table = "\n".join(profile_table(prof))
    assert "| pathways L0 |" in table and "| Conv |" in table


def _traced_node(name: str, trace: str):
    node = onnx.helper.make_node("Identity", ["x"], [name])
    entry = node.metadata_props.add()
    entry.key, entry.value = STACK_TRACE_KEY, trace
    return node


def test_stack_traces_name_import_paths_not_this_machines_folders():
    import softennet.nets.encoder as encoder

    own, lib = Path(encoder.__file__).resolve(), Path(torch.nn.modules.conv.__file__).resolve()
    trace = f'File "{own}", line 106, in forward\n    x = f(x)\n  File "{lib}", line 5, in g'
    inner = onnx.helper.make_graph([_traced_node("z", trace)], "sub",
                                   [], [onnx.helper.make_tensor_value_info("z", onnx.TensorProto.FLOAT, [1])])
    branch = onnx.helper.make_node("If", ["c"], ["w"], then_branch=inner, else_branch=inner)
    elsewhere = 'File "/opt/elsewhere/x.py", line 1, in h'
    graph = onnx.helper.make_graph([_traced_node("y", trace), _traced_node("v", "no file here"), branch,
                                    _traced_node("t", elsewhere)], "g",
                                   [], [onnx.helper.make_tensor_value_info("y", onnx.TensorProto.FLOAT, [1])])
    function = onnx.helper.make_function("local", "f", ["x"], ["u"], [_traced_node("u", trace)], [])
    proto = onnx.helper.make_model(graph, functions=[function])

    assert portable_stack_traces(proto) == 4  # the graph's, the function's and both branches'
    expected = ('File "softennet/nets/encoder.py", line 106, in forward\n    x = f(x)\n'
                '  File "torch/nn/modules/conv.py", line 5, in g')
    assert proto.graph.node[0].metadata_props[0].value == expected
    assert proto.functions[0].node[0].metadata_props[0].value == expected
    assert [a.g.node[0].metadata_props[0].value for a in proto.graph.node[2].attribute] == [expected] * 2
    assert proto.graph.node[1].metadata_props[0].value == "no file here"
    # outside every import root: left as given (portable_path keeps a path the user chose)
    assert proto.graph.node[3].metadata_props[0].value == elsewhere
