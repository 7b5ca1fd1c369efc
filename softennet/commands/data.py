"""``softennet data ...``: render the embedded phantom (``phantom``) and summarise a data folder (``info``)."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from softennet.registry import CAMERAS, DATASETS


def _phantom(args: argparse.Namespace) -> int:
    from softennet.data.phantom import PhantomOptions
    from softennet.data.phantom.render import render_dataset

    opts = PhantomOptions(seed=args.seed, sequences=args.sequences, frames=args.frames, size=args.size,
                          camera=args.camera, fov_deg=args.fov, xi=args.xi, alpha=args.alpha,
                          albedo_only=args.albedo_only, step_cm=args.step,
                          principal_offset=tuple(args.principal_offset))
    timing: dict = {}
    t0 = time.perf_counter()
    man = render_dataset(args.out, opts, force=args.force, progress=not args.quiet, workers=args.workers,
                         timing=timing)
    videos = _write_videos(args.out, man, args.video_fps) if args.video else None
    elapsed = time.perf_counter() - t0
    n = opts.sequences * opts.frames
    render_s = timing.get("render_s", 0.0)
    summary = {"out": str(args.out), "sequences": [s["name"] for s in man["sequences"]], "frames": n,
               "size": opts.size, "camera": opts.camera, "seconds": round(elapsed, 3),
               "frames_per_second": round(n / elapsed, 3) if elapsed > 0 else None,
               "render_frames_per_second": round(n / render_s, 3) if render_s > 0 else None,
               "workers": timing.get("workers"), "splits": man["splits"], "videos": videos}
    if args.json:
        print(json.dumps(summary, indent=2, sort_keys=True))
    else:
        print(f"wrote {n} frames ({opts.sequences} sequences x {opts.frames}, {opts.size}x{opts.size} px, "
              f"{opts.camera}) to {args.out} in {elapsed:.1f} s ({summary['frames_per_second']} frames/s overall; "
              f"rendering alone {summary['render_frames_per_second']} frames/s per process, "
              f"{summary['workers']} process{'es' if summary['workers'] != 1 else ''})")
        print("splits: " + "; ".join(f"{k}: {', '.join(v)}" for k, v in man["splits"].items()))
        if videos:
            print(f"videos: {', '.join(videos['files'])}; their camera (data.camera): {videos['camera']}")
    return 0


def _write_videos(out, man: dict, fps: float) -> dict:
    """Each rendered sequence also as ``<out>/video/<name>.mp4`` (lossless), with ``camera.yaml``
    beside them: the ``data.camera`` mapping of the phantom's camera, which a video cannot carry."""
    import yaml

    from softennet.data import readers
    from softennet.data.images import read_rgb
    from softennet.data.video import write_video
    from softennet.runfiles import atomic_write_text

    folder = Path(out) / "video"
    files = []
    for seq in readers.read_phantom(out, check="none"):
        files.append(str(write_video(folder / f"{seq.name}.mp4", (read_rgb(f) for f in seq.frames), fps=fps)))
    fx, fy, cx, cy, xi, alpha = man["cam"]
    camera = {"model": man["camera"], "fx": fx, "fy": fy, "cx": cx, "cy": cy}
    if CAMERAS.get(man["camera"]).fact("params"):
        camera.update(xi=xi, alpha=alpha)
    atomic_write_text(folder / "camera.yaml", yaml.safe_dump({"camera": camera}, sort_keys=False))
    return {"files": files, "camera": camera, "camera_file": str(folder / "camera.yaml")}


def _info(args: argparse.Namespace) -> int:
    from softennet.data import readers

    layout = args.layout or readers.detect_layout(args.root)
    if DATASETS.get(layout, "--layout").fact("takes_video"):  # frames and videos: described without decoding
        return _frames_info(args, layout)
    seqs = readers.read_dataset(args.root, layout=layout, check="header")
    rows = [{"name": s.name, "frames": len(s), "size": list(s.image_size), "model": s.model,
             "depth": s.has_depth, "poses": s.poses is not None, "runs": len(s.runs)} for s in seqs]
    info = {"root": str(args.root), "layout": layout, "sequences": len(seqs),
            "frames": sum(r["frames"] for r in rows), "per_sequence": rows}
    if readers.is_phantom(Path(args.root)):  # a manifest names the splits
        info["splits"] = readers.read_manifest(args.root).get("splits")
    if args.json:
        print(json.dumps(info, indent=2, sort_keys=True))
        return 0
    print(f"{args.root}: layout {layout}, {info['sequences']} sequences, {info['frames']} frames")
    for r in rows:
        print(f"  {r['name']:>12}  {r['frames']:5d} frames  {r['size'][0]}x{r['size'][1]}  {r['model']}"
              f"  depth={'yes' if r['depth'] else 'no'}  poses={'yes' if r['poses'] else 'no'}")
    if info.get("splits"):
        print("splits: " + "; ".join(f"{k}: {', '.join(v)}" for k, v in info["splits"].items()))
    return 0


def _frames_info(args: argparse.Namespace, layout: str) -> int:
    """Video files and image folders: frames, size (H x W), fps, camera file; no video is decoded to disk."""
    from softennet.data import readers

    rows = readers.describe_frames(args.root)
    info = {"root": str(args.root), "layout": layout, "sequences": len(rows),
            "frames": sum(r["frames"] for r in rows), "per_sequence": rows}
    if args.json:
        print(json.dumps(info, indent=2, sort_keys=True))
        return 0
    print(f"{args.root}: layout {layout}, {info['sequences']} sequences, {info['frames']} frames")
    for r in rows:
        fps = f"  {r['fps']:g} fps" if r["fps"] is not None else ""
        camera = f"cam.txt {r['cam_txt']}" if r["cam_txt"] else "no cam.txt (set data.camera)"
        print(f"  {r['name']:>12}  {r['frames']:5d} frames  {r['size'][0]}x{r['size'][1]}  {r['kind']}{fps}  {camera}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("data", help="render the embedded phantom, inspect data folders",
                       description="Data sets: render the procedural colon phantom (SimCol3D layout) or "
                       "summarise any supported data folder.")
    dsub = p.add_subparsers(dest="data_command", metavar="ACTION")

    ph = dsub.add_parser("phantom", help="render the procedural colon phantom into a folder",
                         description="Render sequences of a procedural colon (curved tube with haustral folds, "
                         "lights on the camera, textured wall) in the SimCol3D layout: Frames_<SEQ>/FrameBuffer_NNNN.png, "
                         "Depth_NNNN.png (16-bit, code/65280*20 cm), SavedPosition_<SEQ>.txt, "
                         "SavedRotationQuaternion_<SEQ>.txt, cam.txt, manifest.json.")
    ph.add_argument("--out", required=True, help="output folder (must be empty unless --force)")
    ph.add_argument("--sequences", type=int, default=9, help="number of sequences (default 9 = 3 materials x 3 lightings)")
    ph.add_argument("--frames", type=int, default=60, help="frames per sequence (default 60)")
    ph.add_argument("--size", type=int, default=256, help="image height = width in pixels (default 256)")
    ph.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ph.add_argument("--camera", choices=CAMERAS.names(), default="pinhole", help="camera model")
    ph.add_argument("--fov", type=float, default=None,
                    help="horizontal field of view in degrees (default 90 pinhole, 120 double sphere)")
    ph.add_argument("--xi", type=float, default=0.4, help="double-sphere xi (default 0.4)")
    ph.add_argument("--alpha", type=float, default=0.55, help="double-sphere alpha (default 0.55)")
    ph.add_argument("--principal-offset", type=float, nargs=2, default=(0.0, 0.0), metavar=("DX", "DY"),
                    help="principal point shift from the image centre as fractions of the image size "
                    "(cx = (W-1)/2 + DX * W; default 0 0)")
    ph.add_argument("--step", type=float, default=0.2, help="mean camera advance per frame in cm (default 0.2)")
    ph.add_argument("--albedo-only", action="store_true",
                    help="write the bare wall albedo (no lights, fall-off or specular): for photometric checks")
    ph.add_argument("--workers", type=int, default=None,
                    help="processes rendering sequences in parallel (default: 2 on a multi-core machine for "
                    "large jobs, else 1; the files do not depend on it)")
    ph.add_argument("--video", action="store_true", help="also write each sequence as a video, "
                    "OUT/video/<name>.mp4 (lossless H.264), with OUT/video/camera.yaml (its data.camera)")
    ph.add_argument("--video-fps", type=float, default=10.0, help="frame rate of --video (default 10)")
    ph.add_argument("--force", action="store_true", help="replace the phantom files in a non-empty folder")
    ph.add_argument("--quiet", action="store_true", help="no progress bar")
    ph.add_argument("--json", action="store_true", help="print a JSON summary")
    ph.set_defaults(func=_phantom)

    info = dsub.add_parser("info", help="summarise a data folder or video (any supported layout)",
                           description="Read a data folder (phantom, SimCol3D, UCL 2019 or plain frames) or a "
                           "video file and print its sequences, frame counts, sizes (H x W) and splits; for "
                           "videos also the frame rate (nothing is decoded to disk).")
    info.add_argument("root", help="data folder or video file")
    info.add_argument("--layout", choices=DATASETS.names(), default=None,
                      help="layout (default: detected)")
    info.add_argument("--json", action="store_true", help="print JSON")
    info.set_defaults(func=_info)

    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
