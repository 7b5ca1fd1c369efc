"""``softennet predict MODEL.onnx INPUT --out DIR``: depth, lumen and steering with onnxruntime only.

Nothing here (nor in ``softennet.deployment.predict``) imports torch.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def _principal_point(args: argparse.Namespace):
    """(cx, cy) from --principal-point or from the --camera file's intrinsic matrix; None: neither."""
    if args.camera is None:
        return tuple(args.principal_point) if args.principal_point else None
    from softennet.data.readers import read_cam_txt
    from softennet.errors import UserError

    if not args.camera.is_file():
        raise UserError(f"--camera {args.camera}: file not found (expected a cam.txt: a 3x3 intrinsic matrix)")
    cam = read_cam_txt(args.camera)
    return float(cam[2]), float(cam[3])


def _run(args: argparse.Namespace) -> int:
    from softennet.deployment.predict import predict

    summary = predict(args.model, args.input, args.out, exr=args.exr, batch_size=args.batch_size,
                      reference_depth=args.reference_depth, threads=args.threads, progress=not args.quiet,
                      write=not args.no_write, queue_size=args.queue_size,
                      principal_point=_principal_point(args))
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        lat = summary["latency_ms"] or {}
        where = f"outputs in {args.out}" if not args.no_write else \
            (f"summary in {args.out / 'predict.json'}" if args.out else "nothing written")
        print(f"{summary['frames']} frames ({summary['frames_with_lumen']} with lumen) in "
              f"{summary['seconds']:.2f} s: {summary['fps']:.1f} fps end to end ({summary['inference_fps']:.1f} fps "
              f"in onnxruntime); latency per frame p50 {lat.get('p50', float('nan')):.1f} ms, "
              f"p95 {lat.get('p95', float('nan')):.1f} ms (batch {summary['batch_size']}); {where}")
        ref = summary.get("reference")
        if ref:
            med = ref["median_centre_error_px"]
            print(f"lumen centre vs ground truth: median error "
                  f"{'n/a' if med is None else f'{med:.2f} px'} over {ref['frames_compared']} frames "
                  f"(lumen missed in {ref['frames_missed']}, spurious in {ref['frames_spurious']})")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "predict", help="run an exported model on frames or a video (onnxruntime only)",
        description="Run MODEL.onnx (from `softennet export`) on a folder of frames, one image or a video. "
        "Writes per frame depth/<name>.png (16-bit), lumen/<name>.png, overlay/<name>.png, and one line "
        "per frame in lumen.csv and lumen.jsonl with the lumen centre, its area, a confidence and the "
        "steering direction (see softennet/deployment/predict.py for the conventions); predict.json sums up, with "
        "frames/s and the per-frame latency p50/p95. Decoding, inference and writing run overlapped "
        "(bounded queues, frame order kept).")
    p.add_argument("model", type=Path, help="the exported .onnx file")
    p.add_argument("input", type=Path, help="a folder of frames, an image, or a video file")
    p.add_argument("--out", type=Path, help="output folder (required unless --no-write)")
    p.add_argument("--exr", action="store_true", help="also write depth/<name>.exr (float32 cm)")
    p.add_argument("--batch-size", type=int, default=1,
                   help="frames per onnxruntime call (default 1: the lowest latency per frame)")
    p.add_argument("--no-write", action="store_true",
                   help="write no per-frame outputs: measure decoding, inference and steering alone "
                   "(predict.json still goes to --out when given)")
    p.add_argument("--queue-size", type=int, default=8,
                   help="frames held between decoding, inference and writing (default 8)")
    p.add_argument("--reference-depth", type=Path, help="folder of ground-truth depth (Depth_NNNN.png): "
                   "adds ground-truth lumen centres and the centre error in pixels")
    origin = p.add_mutually_exclusive_group()
    origin.add_argument("--principal-point", type=float, nargs=2, metavar=("CX", "CY"),
                        help="the camera's principal point in the input frames' pixels (x = column, "
                        "y = row): steering starts there instead of at the image centre")
    origin.add_argument("--camera", type=Path, metavar="CAM_TXT",
                        help="a cam.txt (3x3 intrinsic matrix in the input frames' pixels): steering "
                        "starts at its principal point (cx, cy); instead of --principal-point")
    p.add_argument("--threads", type=int, help="onnxruntime intra-op threads (default: all cores)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_run)
