"""``softennet export SPEC [--metric M --mode min|max] --out DIR``: export the sweep's winner to ONNX.

Exits 0 when the exported model passes the parity check (verified) and, with ``--precision int8``, the
int8 graph is within its accuracy tolerance; 1 when either fails; 2 on a user error.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from softennet.metric_registry import DIRECTIONS


def _run(args: argparse.Namespace) -> int:
    from softennet.commands.sweep import sweep_options
    from softennet.deployment.export import (CARD_JSON, CARD_MD, DEPTH_REL_TOL, LUMEN_AGREEMENT_MIN, MODEL_FILE,
                                             export_selected)

    def say(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr)

    card = export_selected(args.spec, Path(args.out), run=args.run, metric=args.metric, mode=args.mode,
                           store_root=args.store, options=sweep_options(args),
                           announce=lambda msg: print(msg, file=sys.stderr), frames_dir=args.frames,
                           n_frames=args.n_frames, latency_repeats=args.latency_repeats, onnx_path=args.onnx,
                           exporter=args.exporter, precision=args.precision,
                           calibration_frames=args.calibration_frames,
                           int8_tolerance=_tolerance(args.int8_tolerance), progress=say)
    out = Path(args.out)
    if args.json:
        print(json.dumps(card, indent=2, sort_keys=True, default=str))
    else:
        ov, lat = card["parity"]["overall"], card.get("latency")
        parts = []
        if "depth_max_rel_err" in ov:
            parts.append(f"depth max abs err {ov['depth_max_abs_err_cm']:.2e} cm, max rel err "
                         f"{ov['depth_max_rel_err']:.2e} (limit {DEPTH_REL_TOL:g})")
        if "lumen_argmax_agreement" in ov:
            parts.append(f"lumen argmax agreement {ov['lumen_argmax_agreement']:.4%} "
                         f"(limit {LUMEN_AGREEMENT_MIN:.1%})")
        parts += [f"{name}: {s['error']}" for name, s in card["parity"]["sets"].items() if s.get("error")]
        if not ov.get("finite", True):
            parts.append("onnxruntime gave non-finite outputs")
        print(f"parity: {'passed' if card['parity']['passed'] else 'FAILED'}: " + "; ".join(parts))
        if card.get("int8"):
            _print_int8(card["int8"])
        if lat:
            int8 = lat.get("onnxruntime_int8")
            print(f"latency (batch 1, {lat['height']}x{lat['width']}, p50/p95 ms): torch eager "
                  f"{_p(lat['torch_eager'])}, onnxruntime {_p(lat['onnxruntime'])} (x{lat['speedup']:.2f})"
                  + (f", int8 {_p(int8)} (x{lat['speedup_int8']:.2f})" if int8 else ""))
        files = [out / MODEL_FILE] + ([out / card["int8"]["model_file"]] if card.get("int8") else [])
        print(f"wrote {', '.join(map(str, files))}, {out / CARD_JSON}, {out / CARD_MD}"
              + ("" if card["verified"] else "  [NOT VERIFIED]"))
    return 0 if card["verified"] else 1


def _tolerance(items) -> dict | None:
    """``["abs_rel=0.005", ...]`` -> ``{"abs_rel": 0.005}`` (None: the default tolerance)."""
    from softennet.errors import UserError

    if not items:
        return None
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise UserError(f"--int8-tolerance: expected METRIC=NUMBER, got {item!r}")
    return out


def _p(t: dict) -> str:
    return f"{t['p50_ms']:.1f}/{t['p95_ms']:.1f}"


def _print_int8(q: dict) -> None:
    acc, ok = q["accuracy"], q["acceptance"]
    rows = []
    from softennet.metric_registry import GRAPH_FIGURES

    for key in GRAPH_FIGURES:
        a, b = acc["fp32"].get(key), acc["int8"].get(key)
        if a is not None and b is not None:
            rows.append(f"{key} {a:.4f} -> {b:.4f}")
    verdict = "accepted" if ok["accepted"] else f"OUTSIDE the tolerance ({', '.join(ok['failed'])})"
    print(f"int8 (test split, fp32 -> int8): {'; '.join(rows)}; tolerance {ok['tolerance']}: {verdict}")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export", help="export the best finished run of a sweep to ONNX, check parity, write a model card",
        description="Pick the best finished run of the sweep(s) by their selection rule (or --metric/--mode), "
        "export its best checkpoint's inference graph (depth + lumen, no pose) to DIR/model.onnx, "
        "check onnxruntime against PyTorch on real test frames and random inputs, time both, and write "
        "DIR/model_card.json and .md. With --precision int8 also DIR/model_int8.onnx (static "
        "quantization calibrated on the run's training frames), accepted only within a declared "
        "accuracy tolerance on the test split. Exit status 1 when a graph is not verified.")
    p.add_argument("spec", nargs="*", help="sweep spec file(s) whose runs compete")
    p.add_argument("--run", type=Path, help="export this run directory instead of a sweep's winner")
    p.add_argument("--metric", help="rank on this test metric instead of the spec's select.metric")
    p.add_argument("--mode", choices=DIRECTIONS, help="lower or higher is better (default: the metric's direction)")
    p.add_argument("--store", type=Path, help="run store folder (default: the spec's store, relative to the spec file)")
    from softennet.commands.sweep import add_sweep_options

    add_sweep_options(p, only=False)
    p.add_argument("--out", type=Path, required=True, help="output folder for the .onnx and the model card")
    p.add_argument("--frames", type=Path, help="folder of real frames for the parity check "
                   "(default: the run's test split)")
    p.add_argument("--n-frames", type=int, default=8, help="real frames in the parity check (default 8)")
    p.add_argument("--latency-repeats", type=int, default=20,
                   help="timed batch-1 runs per engine, median reported (default 20; 0 skips timing)")
    p.add_argument("--onnx", type=Path, help="verify this existing .onnx against the run's checkpoint "
                   "instead of exporting a new one")
    p.add_argument("--exporter", choices=["dynamo", "torchscript"], default="dynamo",
                   help="torch.onnx exporter: dynamo (torch.export-based, default) or torchscript (legacy, "
                   "faster to export); parity is checked either way")
    p.add_argument("--precision", choices=["fp32", "int8"], default="fp32",
                   help="int8: also write an int8 graph (onnxruntime QDQ static quantization, per-channel "
                   "weights) and its test-split accuracy next to the fp32 graph's (default fp32)")
    p.add_argument("--calibration-frames", type=int, default=None,
                   help="training frames for the int8 calibration (default 64)")
    p.add_argument("--int8-tolerance", nargs="+", metavar="METRIC=WORSE_BY",
                   help="how much worse than fp32 the int8 graph may be on the test split (default "
                   "abs_rel=0.005 lumen_iou=0.01; also rmse, centre_error_px)")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.add_argument("--json", action="store_true", help="print the model card as JSON")
    p.set_defaults(func=_run)
