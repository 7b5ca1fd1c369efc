"""ONNX export of a trained SoftEnNet, its parity check against PyTorch, latency, and the model card.

The exported graph is the inference path only (depth and lumen sub-networks, no pose network):

- input ``image``: (N, 3, H, W) float32 RGB in [0, 1]; the (x - 0.45) / 0.225 normalisation is inside
  the graph. N is dynamic, H and W are the training size (``predict`` resizes other frames).
- output ``depth``: (N, 1, H, W) float32 in cm, scale-ambiguous (self-supervised: only relative depth
  is meaningful; evaluation median-scales it against ground truth).
- output ``lumen``: (N, 2, H, W) float32 softmax probabilities, class 0 = colon wall, 1 = lumen.

A model is marked verified only when onnxruntime reproduces PyTorch on real test frames and on random
inputs within :data:`DEPTH_REL_TOL` (max relative depth error) and :data:`LUMEN_AGREEMENT_MIN` (share
of pixels whose lumen argmax agrees). With ``precision="int8"`` an int8 graph (``softennet/deployment/int8.py``)
is written beside it; parity cannot vouch for that one, so both graphs are measured on the test split
and the int8 graph counts as verified only within its declared tolerance. Everything is written
atomically. Sessions come from :func:`softennet.deployment.onnxrt.make_session`.
"""
from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import io
import os
import platform
import re
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Any, Callable, Optional, Sequence

import numpy as np

from softennet.errors import UserError
from softennet.deployment.int8 import CALIBRATION_FRAMES, INT8_FILE, accept, calibration_frames, quantize_int8
from softennet.metric_registry import GRAPH_FIGURES
from softennet.deployment.onnxrt import make_session
from softennet.paths import portable_path
from softennet.deployment.predict import list_frames, read_frame, resize_image
from softennet.runfiles import atomic_write_json, atomic_write_text, read_json
from softennet.sweep.select import select_winner, selection_rule
from softennet.sweep.spec import load_sweeps, store_root as common_store
from softennet.sweep.store import RunStore
from softennet.version import __version__

OPSET = 18  # pinned: the torch.export-based exporter's native opset, run by onnxruntime >= 1.16
EXPORTERS = ("dynamo", "torchscript")
PRECISIONS = ("fp32", "int8")
INPUT_NAME = "image"
OUTPUT_NAMES = ("depth", "lumen")
DEPTH_REL_TOL = 1e-4
LUMEN_AGREEMENT_MIN = 0.999
MODEL_FILE = "model.onnx"
CARD_JSON = "model_card.json"
CARD_MD = "model_card.md"
CARD_FORMAT = "softennet-model-card/1"
STACK_TRACE_KEY = "pkg.torch.onnx.stack_trace"  # node metadata the torch.export-based exporter writes
_TRACED_FILE = re.compile(r'File "([^"]+)"')
NORMALISATION = {"mean": 0.45, "std": 0.225, "where": "inside the graph: (image - 0.45) / 0.225"}


class ExportError(UserError):
    """The export cannot proceed (no finished run, missing checkpoint, unusable model file)."""


# ---------------------------------------------------------------------------------------------
# the run's checkpoint


def _best_checkpoint(run_dir: Path):
    """``(Config, eval-mode InferenceModel, the card's source.checkpoint)`` of ``run_dir``'s best.pt,
    loaded by :func:`softennet.checkpoint.load_run` (a missing or unusable file raises its
    ``CheckpointError`` naming the file). The card's entry: the file, the
    :class:`~softennet.checkpoint.CheckpointMeta` fields (``epochs_completed``, ``global_step``,
    ``best_epoch``, ...) and the file's sha256."""
    from softennet.checkpoint import load_run
    from softennet.nets.softennet import InferenceModel
    run = load_run(run_dir, "best")
    info = {"path": portable_path(run.path), **run.meta.to_dict(), "sha256": _sha256(run.path)}
    return run.config, InferenceModel(run.model).eval(), info


def read_metrics(run_dir: Path) -> dict:
    return read_json(Path(run_dir) / "metrics.json", "final test metrics") or {}


# ---------------------------------------------------------------------------------------------
# export


def export_onnx(model, path: Path, height: int, width: int, opset: int = OPSET,
                metadata: Optional[dict[str, str]] = None, exporter: str = "dynamo") -> Path:
    """Export ``model`` (forward(image (N,3,H,W)) -> (depth (N,1,H,W), lumen (N,2,H,W))) to ``path``.

    Dynamic batch axis ``N``, fixed H and W, opset ``opset``; ``metadata`` goes into the model's
    ``metadata_props`` (read back by onnxruntime as ``custom_metadata_map``). Written atomically.
    ``exporter``: ``"dynamo"`` (torch.export-based, torch's default and maintained path) or
    ``"torchscript"`` (the legacy tracer: about 3x faster to export, deprecated since torch 2.9).
    Either way the result is checked by :func:`parity_check`, not trusted.
    """
    import onnx
    import torch

    if exporter not in EXPORTERS:
        raise UserError(f"exporter: expected one of {', '.join(EXPORTERS)}, got {exporter!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    model = model.eval()
    names = tuple(getattr(model, "output_names", OUTPUT_NAMES))
    example = torch.rand(2, 3, height, width, generator=torch.Generator().manual_seed(0))
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp.onnx", dir=path.parent)
    os.close(fd)
    try:
        with torch.no_grad():
            if exporter == "dynamo":
                batch = torch.export.Dim("N", min=1, max=4096)
                with contextlib.redirect_stdout(io.StringIO()):  # the exporter prints its stages
                    program = torch.onnx.export(
                        model, (example,), input_names=[INPUT_NAME], output_names=list(names),
                        opset_version=opset, dynamo=True, dynamic_shapes=({0: batch},), verbose=False,
                        external_data=False)
                proto = program.model_proto
            else:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", DeprecationWarning)
                    torch.onnx.export(
                        model, (example,), tmp, input_names=[INPUT_NAME], output_names=list(names),
                        opset_version=opset, dynamo=False,
                        dynamic_axes={n: {0: "N"} for n in (INPUT_NAME, *names)})
                proto = onnx.load_model(tmp)
        portable_stack_traces(proto)
        for key, value in (metadata or {}).items():
            entry = proto.metadata_props.add()
            entry.key, entry.value = str(key), str(value)
        onnx.checker.check_model(proto)
        onnx.save_model(proto, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def _source_roots() -> list[Path]:
    """The folders Python imports from (``sys.path``) and the checkout holding ``softennet``, deepest
    first: a traced source file is named relative to the first that holds it."""
    roots = {Path(__file__).resolve().parents[2]}  # softennet/deployment/export.py -> the checkout
    roots |= {Path(p).resolve() for p in sys.path if p and Path(p).is_dir()}
    return sorted((r for r in roots if len(r.parts) > 1), key=lambda r: len(r.parts), reverse=True)


def _import_path(path: str, roots: Sequence[Path]) -> str:
    """``path`` (a traced source file) as ``softennet/nets/encoder.py`` or ``torch/nn/modules/conv.py``
    when it lies under one of ``roots``, else as :func:`~softennet.paths.portable_path` writes it."""
    file = Path(path)
    if not file.is_absolute():
        return path
    for candidate in (file, file.resolve()):
        for root in roots:
            if candidate.is_relative_to(root):
                return candidate.relative_to(root).as_posix()
    return portable_path(file)


def _graph_nodes(graph):
    """Every node of ``graph`` (an onnx GraphProto) and of the subgraphs its nodes hold (If, Loop)."""
    for node in graph.node:
        yield node
        for attr in node.attribute:
            if attr.HasField("g"):
                yield from _graph_nodes(attr.g)
            for sub in attr.graphs:
                yield from _graph_nodes(sub)


def portable_stack_traces(proto) -> int:
    """Rewrite in place the source files named in the Python stack traces the torch.export-based
    exporter records on each node (metadata ``pkg.torch.onnx.stack_trace``) as import paths, so that
    a model file shared or shipped to a robot holds no absolute path of the machine that exported it;
    the traces still say which line made each node. Main graph, subgraphs and local functions.
    Returns the number of traces changed."""
    roots = _source_roots()
    nodes = [*_graph_nodes(proto.graph), *(n for f in proto.functions for n in f.node)]
    changed = 0
    for node in nodes:
        for entry in node.metadata_props:
            if entry.key != STACK_TRACE_KEY:
                continue
            value = _TRACED_FILE.sub(lambda m: f'File "{_import_path(m.group(1), roots)}"', entry.value)
            if value != entry.value:
                entry.value, changed = value, changed + 1
    return changed


# ---------------------------------------------------------------------------------------------
# parity


def compare_outputs(ref: dict[str, np.ndarray], got: dict[str, np.ndarray]) -> dict:
    """Errors of onnxruntime's outputs ``got`` against PyTorch's ``ref`` (same keys).

    ``depth`` (N, 1, H, W) cm: max absolute and max relative error, relative = |got - ref| / |ref| per
    pixel (ref >= min_depth > 0). ``lumen`` (N, 2, H, W) probabilities: max absolute error and the share
    of pixels whose argmax over the 2 classes agrees. Non-finite onnxruntime outputs give
    ``finite: False`` and null figures (the card stays valid JSON).
    """
    out: dict[str, Any] = {}
    finite = True
    for name, r in ref.items():
        g = got[name]
        if g.shape != r.shape:
            raise ExportError(f"output {name!r}: onnxruntime shape {g.shape} != PyTorch shape {r.shape}")
        finite = finite and bool(np.isfinite(g).all())
        out["n"] = int(r.shape[0])
    if "depth" in ref:
        d_ref = ref["depth"].astype(np.float64)
        abs_err = np.abs(got["depth"].astype(np.float64) - d_ref)
        rel_err = abs_err / np.maximum(np.abs(d_ref), np.finfo(np.float64).tiny)
        out["depth_max_abs_err_cm"] = float(abs_err.max()) if finite else None
        out["depth_max_rel_err"] = float(rel_err.max()) if finite else None
    if "lumen" in ref:
        agree = np.argmax(got["lumen"], axis=1) == np.argmax(ref["lumen"], axis=1)
        out["lumen_prob_max_abs_err"] = float(np.abs(got["lumen"].astype(np.float64) - ref["lumen"]).max()) \
            if finite else None
        out["lumen_argmax_agreement"] = float(agree.mean()) if finite else None
    out["finite"] = finite
    return out


def _set_passes(s: dict, rel_tol: float, min_agreement: float) -> bool:
    return (s["finite"] and s.get("depth_max_rel_err", 0.0) <= rel_tol
            and s.get("lumen_argmax_agreement", 1.0) >= min_agreement)


def parity_check(onnx_path: Path, model, inputs: dict[str, np.ndarray],
                 rel_tol: float = DEPTH_REL_TOL, min_agreement: float = LUMEN_AGREEMENT_MIN) -> dict:
    """Run ``model`` (PyTorch) and ``onnx_path`` (onnxruntime) on each named input (N, 3, H, W) float32.

    Returns ``{"passed": bool, "criteria": ..., "sets": {name: compare_outputs(...)}, "overall": ...}``;
    ``passed`` needs every set within ``rel_tol`` and ``min_agreement`` (and finite outputs).
    """
    import torch

    names = tuple(getattr(model, "output_names", OUTPUT_NAMES))
    sess = make_session(onnx_path)
    have = [o.name for o in sess.get_outputs()]
    if sorted(have) != sorted(names):
        raise ExportError(f"{onnx_path}: graph outputs {have} do not match the model's {list(names)}")
    sets = {}
    for name, x in inputs.items():
        x = np.ascontiguousarray(x, dtype=np.float32)
        with torch.no_grad():
            ref = model(torch.from_numpy(x))
        ref = dict(zip(names, (t.numpy() for t in ref)))
        try:
            got = dict(zip(names, sess.run(list(names), {INPUT_NAME: x})))
        except Exception as exc:  # a graph that cannot run these inputs fails parity, it does not crash
            sets[name] = {"n": int(x.shape[0]), "finite": False, "error": str(exc).strip().splitlines()[0]}
            continue
        sets[name] = compare_outputs(ref, got)
    overall: dict[str, Any] = {"finite": all(s["finite"] for s in sets.values())}
    for key, pick in (("depth_max_abs_err_cm", max), ("depth_max_rel_err", max),
                      ("lumen_prob_max_abs_err", max), ("lumen_argmax_agreement", min)):
        vals = [s[key] for s in sets.values() if s.get(key) is not None]
        if vals:
            overall[key] = pick(vals)
    passed = bool(sets) and all(_set_passes(s, rel_tol, min_agreement) for s in sets.values())
    return {"passed": passed,
            "criteria": {"depth_max_rel_err": rel_tol, "lumen_argmax_agreement_min": min_agreement},
            "sets": sets, "overall": overall}


def random_inputs(height: int, width: int, batches: Sequence[int] = (1, 3), seed: int = 0) -> dict:
    """Uniform [0, 1) inputs of each batch size (float32 (N, 3, H, W)), seeded."""
    rng = np.random.default_rng(seed)
    return {f"random_b{n}": rng.random((n, 3, height, width), dtype=np.float32) for n in batches}


def real_frames_from_config(cfg, n: int) -> tuple[np.ndarray, str]:
    """Up to ``n`` evenly spaced target frames (n, 3, H, W) of the run's test split (its train split
    when it has no test split: a run trained on all of one video), and a description."""
    from softennet.data.pairs import PairDataset

    ds = PairDataset(cfg.data, "test")
    if len(ds) == 0:
        ds = PairDataset(cfg.data, "train")  # raises a DataError naming the data when it is empty too
    idx = np.unique(np.linspace(0, len(ds) - 1, num=min(n, len(ds))).round().astype(int))
    frames = np.stack([ds[int(i)]["target"].numpy() for i in idx]).astype(np.float32)
    return frames, f"{cfg.data.dataset} {ds.split} split, items {idx.tolist()} of {len(ds)}"


def real_frames_from_folder(folder: Path, height: int, width: int, n: int) -> tuple[np.ndarray, str]:
    """Up to ``n`` evenly spaced frames of an image folder, resized to (height, width): (n, 3, H, W)."""
    files = list_frames(Path(folder))
    idx = np.unique(np.linspace(0, len(files) - 1, num=min(n, len(files))).round().astype(int))
    frames = [resize_image(read_frame(files[int(i)]), height, width).transpose(2, 0, 1) for i in idx]
    return np.stack(frames).astype(np.float32), f"{folder}: {len(idx)} of {len(files)} frames"


# ---------------------------------------------------------------------------------------------
# latency


def median_latency_ms(fn: Callable[[], Any], repeats: int, warmup: int = 2) -> dict:
    """Call ``fn`` ``warmup`` times untimed, then ``repeats`` times; median (= p50), p95 and spread in ms."""
    if repeats < 1:
        raise UserError(f"latency repeats must be >= 1, got {repeats}")
    for _ in range(max(0, warmup)):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return {"median_ms": statistics.median(times), "p50_ms": float(np.percentile(times, 50)),
            "p95_ms": float(np.percentile(times, 95)), "min_ms": min(times), "max_ms": max(times),
            "repeats": repeats, "warmup": warmup}


# Idle worker threads of one engine spin for a while after a call (onnxruntime's pool, PyTorch's
# OpenMP); timing the other engine at once would share the cores with them.
SETTLE_S = 0.2


def measure_latency(onnx_path: Path, model, height: int, width: int, repeats: int = 20,
                    warmup: int = 3, int8_path: Optional[Path] = None) -> dict:
    """Batch-1 latency of PyTorch eager (no_grad) versus onnxruntime (CPU), same thread count; with
    ``int8_path`` also the int8 graph. Engines are timed one after the other, :data:`SETTLE_S` apart."""
    import torch

    threads = torch.get_num_threads()
    x = np.random.default_rng(1).random((1, 3, height, width), dtype=np.float32)
    xt = torch.from_numpy(x)

    def run_torch():
        with torch.no_grad():
            model(xt)

    engines = {"torch_eager": run_torch}
    for key, path in (("onnxruntime", onnx_path), ("onnxruntime_int8", int8_path)):
        if path is not None:
            sess = make_session(path, threads=threads)
            engines[key] = (lambda s=sess: s.run(None, {INPUT_NAME: x}))
    timed = {}
    for key, fn in engines.items():
        time.sleep(SETTLE_S)
        timed[key] = median_latency_ms(fn, repeats, warmup)
    eager = timed["torch_eager"]["median_ms"]
    out = {"batch": 1, "height": height, "width": width, "threads": threads,
           "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                       "cpu_count": os.cpu_count()}, **timed}
    out["speedup"] = eager / timed["onnxruntime"]["median_ms"]
    if "onnxruntime_int8" in timed:
        out["speedup_int8"] = eager / timed["onnxruntime_int8"]["median_ms"]
    return out


# ---------------------------------------------------------------------------------------------
# the card


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _versions() -> dict:
    import onnx
    import onnxruntime
    import torch


    return {"softennet": __version__, "torch": torch.__version__, "onnx": onnx.__version__,
            "onnxruntime": onnxruntime.__version__, "python": platform.python_version()}


def io_spec(height: int, width: int, min_depth: float, max_depth: float,
            outputs: Sequence[str] = OUTPUT_NAMES) -> dict:
    """Input and output specification of the exported graph (the card's ``input``/``outputs``)."""
    spec = {
        "input": {
            INPUT_NAME: {"shape": ["N", 3, height, width], "dtype": "float32", "layout": "NCHW",
                         "channels": "RGB", "range": [0.0, 1.0],
                         "normalisation": NORMALISATION,
                         "resize": f"frames of another size are resized to {height}x{width} by the caller "
                                   "(softennet predict does it and maps the outputs back)"}},
        "outputs": {
            "depth": {"shape": ["N", 1, height, width], "dtype": "float32", "units": "cm",
                      "range": [min_depth, max_depth],
                      "semantics": "z-depth along the optical axis; SCALE-AMBIGUOUS (self-supervised "
                                   "monocular training): relative depth only, multiply by a per-frame scale "
                                   "(e.g. median(gt)/median(pred)) before reading it as centimetres"},
            "lumen": {"shape": ["N", 2, height, width], "dtype": "float32",
                      "semantics": "softmax probabilities; channel 0 = colon wall, channel 1 = lumen; "
                                   "mask = argmax over channels"}},
    }
    spec["outputs"] = {k: v for k, v in spec["outputs"].items() if k in outputs}
    spec["dynamic_axes"] = {name: {"0": "N"} for name in (INPUT_NAME, *spec["outputs"])}
    return spec


def render_card_md(card: dict) -> str:
    """The Markdown twin of the JSON card."""
    if card["verified"]:
        status = "VERIFIED"
    else:
        status = "NOT VERIFIED (parity failed)" if not card["parity"]["passed"] else \
            "NOT VERIFIED (int8 graph outside its accuracy tolerance)"
    lines = [f"# SoftEnNet ONNX model card: `{card['model_file']}`", "", f"**Status: {status}**", ""]
    lines += _md_source(card) + _md_io(card) + _md_parity(card["parity"])
    if card.get("int8"):
        lines += _md_int8(card["int8"])
    if card.get("latency"):
        lines += _md_latency(card["latency"])
    lines += ["", f"Created {card['created']} with {card['versions']}.", ""]
    return "\n".join(lines)


def _md_source(card: dict) -> list[str]:
    src = card["source"]
    lines = ["## Source",
             f"- run id: `{src.get('run_id')}` ({src.get('run_dir')})",
             f"- sweep: {src.get('sweeps') or '-'}; label: {src.get('label') or '-'}",
             f"- selection: {src.get('selection')}",
             f"- checkpoint: `{src['checkpoint'].get('path')}` ({src['checkpoint'].get('epochs_completed')} epochs "
             f"completed, step {src['checkpoint'].get('global_step')})",
             f"- model: tasks {card['config']['model']['tasks']}, pathway `{card['config']['model']['pathway']}`,"
             f" loss weighting `{card['config']['loss']['weighting']}`",
             f"- ONNX opset {card['opset']}, {card.get('exporter')} exporter, sha256 `{card['sha256']}`", "",
             "## Metrics (the run's test split)", ""]
    metrics = card.get("metrics") or {}
    scalars = {k: v for k, v in metrics.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}
    if scalars:
        lines += ["| metric | value |", "|---|---|"]
        # counts (frames, epochs, steps) as integers, measurements to 4 decimals
        lines += [f"| {k} | {v if isinstance(v, int) else f'{v:.4f}'} |" for k, v in scalars.items()]
    else:
        lines.append("(no metrics.json in the run directory)")
    return lines


def _md_io(card: dict) -> list[str]:
    spec_in = card["input"][INPUT_NAME]
    lines = ["", "## Input",
             f"- `{INPUT_NAME}`: {spec_in['shape']} {spec_in['dtype']}, {spec_in['channels']} in "
             f"[0, 1]; N (batch) is dynamic",
             f"- normalisation: {spec_in['normalisation']['where']}", f"- {spec_in['resize']}", "",
             "## Outputs"]
    for name, spec in card["outputs"].items():
        unit = f" {spec['units']}" if "units" in spec else ""
        lines.append(f"- `{name}`: {spec['shape']} {spec['dtype']}{unit}: {spec['semantics']}")
    return lines


def _md_parity(par: dict) -> list[str]:
    crit = par["criteria"]
    lines = ["", "## Parity (onnxruntime vs PyTorch)",
             f"Criteria: depth max relative error <= {crit['depth_max_rel_err']:g}, lumen argmax "
             f"agreement >= {crit['lumen_argmax_agreement_min']:.3%}. Result: "
             f"**{'passed' if par['passed'] else 'FAILED'}**.", "",
             "| input set | N | depth max abs err (cm) | depth max rel err | lumen prob max abs err "
             "| lumen argmax agreement |", "|---|---|---|---|---|---|"]

    def fmt(s: dict, key: str, pct: bool = False) -> str:
        if s.get(key) is None:
            return "-" if key not in s else "non-finite"
        return f"{s[key]:.5%}" if pct else f"{s[key]:.3e}"

    for name, s in par["sets"].items():
        lines.append(f"| {name} | {s['n']} | {fmt(s, 'depth_max_abs_err_cm')} | {fmt(s, 'depth_max_rel_err')} "
                     f"| {fmt(s, 'lumen_prob_max_abs_err')} | {fmt(s, 'lumen_argmax_agreement', True)} |")
    for name, s in par["sets"].items():
        if s.get("error"):
            lines.append(f"\n{name}: onnxruntime could not run the graph: {s['error']}")
    if par.get("real_frames"):
        lines.append(f"\nReal frames: {par['real_frames']}")
    return lines


def _md_int8(q: dict) -> list[str]:
    acc, ok = q["accuracy"], q["acceptance"]
    lines = ["", f"## int8 graph: `{q['model_file']}`",
             f"**{'Accepted (verified)' if ok['accepted'] else 'NOT VERIFIED: outside the tolerance'}**; "
             f"sha256 `{q['sha256']}`.", "",
             f"onnxruntime static quantization ({q['format']}): weights {q['weights']}, activations "
             f"{q['activations']}; quantized operators {', '.join(q['quantized_ops'])}; kept in float: "
             f"{', '.join(q['float_parts'])} ({q['float_nodes']} nodes). Calibration: {q['calibration']}.", "",
             f"Accuracy on the test split ({acc['fp32'].get('n_frames')} frames), both graphs run by "
             "onnxruntime:", "",
             "| metric | fp32 | int8 | int8 - fp32 | allowed |", "|---|---|---|---|---|"]
    for key in GRAPH_FIGURES:
        a, b = acc["fp32"].get(key), acc["int8"].get(key)
        if a is None and b is None:
            continue
        allowed = ok["tolerance"].get(key)
        bound = "-" if allowed is None else f"worse by <= {allowed:g}"
        delta = "-" if a is None or b is None else f"{b - a:+.4f}"
        lines.append(f"| {key} | {_num(a)} | {_num(b)} | {delta} | {bound} |")
    if ok["failed"]:
        lines.append(f"\nOutside the tolerance: {', '.join(ok['failed'])}.")
    return lines


def _num(v, spec: str = ".4f") -> str:
    return "-" if v is None else format(v, spec)


def _md_latency(lat: dict) -> list[str]:
    t0 = lat["torch_eager"]
    lines = ["", "## Latency (batch 1, this machine)",
             f"{lat['height']}x{lat['width']}, {lat['threads']} threads, {lat['machine']['processor']} "
             f"({lat['machine']['cpu_count']} CPUs); {t0['repeats']} timed runs per engine after "
             f"{t0['warmup']} warm-up runs.", "",
             "| engine | p50 ms | p95 ms | min ms | max ms | fps (p50) |", "|---|---|---|---|---|---|"]
    for key, label in (("torch_eager", "PyTorch eager"), ("onnxruntime", "onnxruntime fp32"),
                       ("onnxruntime_int8", "onnxruntime int8")):
        t = lat.get(key)
        if t:
            p50 = t.get("p50_ms", t["median_ms"])
            lines.append(f"| {label} | {p50:.2f} | {_num(t.get('p95_ms'), '.2f')} | {t['min_ms']:.2f} | {t['max_ms']:.2f} "
                         f"| {1e3 / p50:.1f} |")
    if lat.get("speedup"):
        lines.append(f"\nonnxruntime speed-up over PyTorch eager: {lat['speedup']:.2f}x"
                     + (f" (int8: {lat['speedup_int8']:.2f}x)" if lat.get("speedup_int8") else ""))
    return lines


def write_card(out_dir: Path, card: dict) -> tuple[Path, Path]:
    out_dir = Path(out_dir)
    atomic_write_json(out_dir / CARD_JSON, card)
    atomic_write_text(out_dir / CARD_MD, render_card_md(card))
    return out_dir / CARD_JSON, out_dir / CARD_MD


# ---------------------------------------------------------------------------------------------
# the whole step


def export_run(run_dir: Path, out_dir: Path, *, source: Optional[dict] = None,
               frames_dir: Optional[Path] = None, n_frames: int = 8, latency_repeats: int = 20,
               latency_warmup: int = 3, onnx_path: Optional[Path] = None, exporter: str = "dynamo",
               precision: str = "fp32", calibration_frames: Optional[int] = None,
               int8_tolerance: Optional[dict] = None, progress=None) -> dict:
    """Export ``run_dir``'s best checkpoint to ``out_dir``/model.onnx, check parity, write the card.

    ``onnx_path`` given: verify that existing file against the checkpoint instead of exporting
    (it is copied to ``out_dir`` when it lives elsewhere). Real frames come from ``frames_dir`` or, by
    default, from the run's test split. ``precision="int8"``: also write ``model_int8.onnx``
    (:mod:`softennet.deployment.int8`, calibrated on ``calibration_frames`` training frames), measure both
    graphs on the test split and accept the int8 one within ``int8_tolerance`` (default
    :data:`softennet.deployment.int8.TOLERANCE`). Returns the card: ``card["verified"]`` is true when the
    fp32 graph passed parity and, with int8, the int8 graph is within its tolerance.
    """

    if precision not in PRECISIONS:
        raise UserError(f"precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    say = progress or (lambda msg: None)
    cfg, model, ckpt_info = _best_checkpoint(run_dir)
    height, width = cfg.data.height, cfg.data.width
    target = out_dir / MODEL_FILE
    say("loading real test frames")  # before exporting: a missing data set fails fast
    if frames_dir is not None:
        real, real_desc = real_frames_from_folder(Path(frames_dir), height, width, n_frames)
    else:
        real, real_desc = real_frames_from_config(cfg, n_frames)
    for stale in (out_dir / CARD_JSON, out_dir / CARD_MD, out_dir / INT8_FILE):
        if stale.exists():  # an old card or int8 graph must not sit beside a new model
            stale.unlink()
    _place_graph(model, target, onnx_path, exporter, _graph_metadata(run_dir.name, cfg), say)
    say("checking parity with onnxruntime")
    parity = parity_check(target, model, {"real_frames": real, **random_inputs(height, width)})
    parity["real_frames"] = real_desc
    int8 = _int8_section(cfg, target, out_dir, calibration_frames, int8_tolerance, say) \
        if precision == "int8" else None
    latency = None
    if latency_repeats > 0:
        say(f"timing batch 1 ({latency_repeats} runs each)")
        latency = measure_latency(target, model, height, width, latency_repeats, latency_warmup,
                                  int8_path=out_dir / INT8_FILE if int8 else None)
    card = {
        "format": CARD_FORMAT, "model_file": MODEL_FILE, "sha256": _sha256(target),
        "verified": bool(parity["passed"]) and (int8 is None or int8["verified"]),
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "versions": _versions(), "opset": OPSET, "precision": precision,
        "exporter": exporter if onnx_path is None else f"existing file {portable_path(onnx_path)}",
        "source": {"run_id": run_dir.name, "run_dir": portable_path(run_dir), "checkpoint": ckpt_info,
                   **(source or {})},
        "config": cfg.model_dump(mode="json"),
        "metrics": read_metrics(run_dir),
        **io_spec(height, width, cfg.model.min_depth, cfg.model.max_depth, model.output_names),
        "parity": parity, "int8": int8, "latency": latency,
    }
    write_card(out_dir, card)
    return card


def _graph_metadata(run_id: str, cfg) -> dict[str, str]:
    """What the exported graph carries in ``metadata_props`` (read back by predict)."""
    return {"softennet.run_id": run_id, "softennet.height": str(cfg.data.height),
            "softennet.width": str(cfg.data.width), "softennet.min_depth_cm": str(cfg.model.min_depth),
            "softennet.max_depth_cm": str(cfg.model.max_depth), "softennet.card": CARD_JSON,
            "softennet.precision": "fp32"}


def _place_graph(model, target: Path, onnx_path: Optional[Path], exporter: str, metadata: dict, say) -> None:
    """Export ``model`` to ``target``, or copy the existing ``onnx_path`` there (checked to load first)."""
    import shutil

    height, width = int(metadata["softennet.height"]), int(metadata["softennet.width"])
    if onnx_path is None:
        say(f"exporting {metadata['softennet.run_id']} at {height}x{width}, opset {OPSET} ({exporter} exporter)")
        export_onnx(model, target, height, width, metadata=metadata, exporter=exporter)
        return
    onnx_path = Path(onnx_path)
    if not onnx_path.is_file():
        raise ExportError(f"{onnx_path}: ONNX file not found")
    make_session(onnx_path)  # a file that is not ONNX fails here, naming it, before anything is written
    if onnx_path.resolve() != target.resolve():
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(f".{target.name}.tmp")
        shutil.copyfile(onnx_path, tmp)
        os.replace(tmp, target)


def _int8_section(cfg, fp32_path: Path, out_dir: Path, n_calibration: Optional[int],
                  tolerance: Optional[dict], say) -> dict:
    """Quantize ``fp32_path`` beside it, measure both graphs on the test split, apply the tolerance."""
    from softennet.deployment.graph_eval import graph_accuracy
    n = CALIBRATION_FRAMES if n_calibration is None else int(n_calibration)
    say(f"quantizing to int8, calibrated on {n} training frames")
    frames, desc = calibration_frames(cfg.data, n)
    path = out_dir / INT8_FILE
    info = quantize_int8(fp32_path, path, frames)
    say("measuring the fp32 and int8 graphs on the test split")
    accuracy = {"fp32": graph_accuracy(fp32_path, cfg.data), "int8": graph_accuracy(path, cfg.data)}
    acceptance = accept(accuracy["fp32"], accuracy["int8"], tolerance)
    return {**info, "sha256": _sha256(path), "calibration": desc, "accuracy": accuracy,
            "acceptance": acceptance, "verified": acceptance["accepted"]}


def select_run(spec_paths: Sequence[Path], metric: Optional[str] = None, mode: Optional[str] = None,
               store_root: Optional[Path] = None, options=None) -> tuple[Path, dict]:
    """The winner of the sweeps in ``spec_paths``: (run dir, source record for the card).

    Uses the sweep layer's selection rule (``selection_rule``, ``select_winner``): ``metric``/``mode``
    override the specs' ``select`` (a metric without a mode ranks in its registered direction);
    ``store_root`` overrides the specs' run store (which must exist); ``options`` is the command
    line's ``SweepOptions`` (``--set``, ``--seeds``).
    """
    specs = load_sweeps([Path(p) for p in spec_paths], options)
    if not specs:
        raise ExportError("no sweep spec given")
    store = RunStore(common_store(specs, store_root))
    store.require("--store" if store_root is not None else f"named by {', '.join(str(s.path) for s in specs)}")
    sel_metric, sel_mode = selection_rule(specs, metric, mode)
    variant, metrics = select_winner(specs, store, metric=sel_metric, mode=sel_mode)
    run_dir = Path(store.run_dir(variant.id))
    source = {"sweeps": [s.name for s in specs], "spec_files": [str(s.path) for s in specs],
              "label": variant.label, "display": variant.display, "seed": variant.seed,
              "selection": {"metric": sel_metric, "mode": sel_mode, "value": (metrics or {}).get(sel_metric)}}
    return run_dir, source


def export_selected(spec_paths: Sequence[Path], out_dir: Path, *, run: Optional[Path] = None,
                    metric: Optional[str] = None, mode: Optional[str] = None, store_root: Optional[Path] = None,
                    options=None, announce=None, **export_options) -> dict:
    """``softennet export``: the winner of the sweeps in ``spec_paths`` (:func:`select_run`), or the
    run directory ``run``, exported by :func:`export_run` (``export_options``: its keywords) into
    ``out_dir``. ``announce`` gets the line naming the winner. Returns the model card."""
    if bool(spec_paths) == bool(run):
        raise UserError("export: give sweep spec file(s) or --run RUN_DIR (exactly one of the two)")
    if run and (metric or mode or (options is not None and not options.empty)):
        raise UserError("export: --metric/--mode/--set/--seeds select among a sweep's runs; they do not apply with --run")
    if run:
        run_dir, source = Path(run), {"selection": "given explicitly (--run)"}
    else:
        run_dir, source = select_run(spec_paths, metric, mode, store_root, options=options)
        sel = source["selection"]
        if announce is not None:
            announce(f"winner: {source['label']} (run {run_dir.name}), {sel['metric']} = {sel['value']} ({sel['mode']})")
    return export_run(run_dir, Path(out_dir), source=source, **export_options)
