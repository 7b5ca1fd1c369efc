"""How much of the photometric error a warp could remove, and how much a trained run removes.

On evenly spaced pairs of a split, prints the photometric error (docs/method.md#photometric-loss,
eta 0.85, SSIM window 3; mean over each frame's ego mask, no validity mask, no clip) of:

- the unwarped source (``identity``);
- the source warped with the ground-truth depth and pose (``gt``: what a perfect model reaches);
- a constant depth (the ground truth's median) with the ground-truth pose;
- with a checkpoint: the model's own depth and pose, the model's depth (median-scaled) with the
  ground-truth pose, and the predicted pose against the truth (rotation angle, translation length,
  cosine of the translation directions, forward translation / median depth).

Usage: ``python scripts/photometric_headroom.py SOURCE [--checkpoint best|last | --untrained]
[--split train|val|test] [--pairs N]`` (SOURCE: a run directory, or a preset name or config file;
``--checkpoint``: that run's checkpoint; ``--untrained``: the network as initialised by the
configuration's seed, the starting point of a run; neither: the warp baselines only).
"""
import argparse
from pathlib import Path

import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Subset

from softennet.checkpoint import load_run
from softennet.config import load_config
from softennet.data.pairs import build_datasets
from softennet.geometry.warp import view_synthesis
from softennet.losses import photometric_map
from softennet.nets.softennet import SoftEnNet


def masked_error(target, synth, mask):
    """Mean photometric error over ``mask`` (B, 1, H, W), over the whole batch."""
    err = photometric_map(target, synth)
    return float((err * mask).sum() / mask.sum().clamp(min=1))


def warp_error(batch, depth, T, camera_model):
    out = view_synthesis(batch["source"], depth, T, batch["cam"], model=camera_model)
    return masked_error(batch["target"], out["image"], out["mask"].float())


def rotation_deg(R):
    cos = ((R.diagonal(dim1=1, dim2=2).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.rad2deg(torch.acos(cos))


def load_model(args, ap):
    """(config, model or None) for SOURCE: a run's checkpoint, the untrained network, or no model."""
    run_dir = Path(args.source)
    if args.checkpoint:
        if args.untrained:
            ap.error("give --checkpoint or --untrained, not both")
        if not run_dir.is_dir():
            ap.error(f"--checkpoint: {run_dir} is not a run directory")
        run = load_run(run_dir, args.checkpoint)
        return run.config, run.model
    cfg = load_config(str(run_dir / "config.yaml") if run_dir.is_dir() else args.source)
    if not args.untrained:
        return cfg, None
    torch.manual_seed(cfg.seed)
    return cfg, SoftEnNet.from_config(cfg.model).eval()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("source", help="a run directory, or a preset name or config file")
    ap.add_argument("--checkpoint", choices=["best", "last"], help="the run's checkpoint to measure")
    ap.add_argument("--split", default="train", choices=["train", "val", "test"])
    ap.add_argument("--pairs", type=int, default=64)
    ap.add_argument("--untrained", action="store_true", help="the network at initialisation (config seed)")
    args = ap.parse_args()
    torch.set_num_threads(1)

    cfg, model = load_model(args, ap)
    ds = build_datasets(cfg.data, seed=cfg.seed)[args.split]
    step = max(1, len(ds) // args.pairs)
    idx = list(range(0, len(ds), step))[: args.pairs]
    b = next(iter(DataLoader(Subset(ds, idx), batch_size=len(idx))))
    cam_model = ds.camera_model
    gt_depth, gt_T = b["depth_target"], b["T_t2s"]
    ones = torch.ones_like(gt_depth)
    print(f"{len(idx)} {args.split} pairs; true rotation median {rotation_deg(gt_T[:, :3, :3]).median():.2f} deg, "
          f"translation median {gt_T[:, :3, 3].norm(dim=1).median():.3f} cm, depth median {gt_depth.median():.2f} cm")
    print(f"identity                     {masked_error(b['target'], b['source'], ones):.4f}")
    print(f"gt depth + gt pose           {warp_error(b, gt_depth, gt_T, cam_model):.4f}")
    const = torch.full_like(gt_depth, float(gt_depth.median()))
    print(f"constant depth + gt pose     {warp_error(b, const, gt_T, cam_model):.4f}")
    if model is None:
        return
    if hasattr(model, "set_alpha"):
        model.set_alpha(cfg.alpha.at(cfg.train.epochs - 1))
    with torch.no_grad():
        disp = model(b["target"])["disp"][0]
        disp = F.interpolate(disp, size=b["target"].shape[-2:], mode="bilinear", align_corners=False)
        depth = model.depth(disp)
        T = model.pose(b["target"], b["source"], source_after=b["source_after"])
    scaled = depth * (gt_depth.median() / depth.median())
    print(f"model depth + model pose     {warp_error(b, depth, T, cam_model):.4f}")
    print(f"model depth (scaled) + gt pose {warp_error(b, scaled, gt_T, cam_model):.4f}")
    t_pred, t_true = T[:, :3, 3], gt_T[:, :3, 3]
    cos = F.cosine_similarity(t_pred, t_true, dim=1)
    print(f"pose: rotation median {rotation_deg(T[:, :3, :3]).median():.2f} deg, translation median "
          f"{t_pred.norm(dim=1).median():.4f}, direction cosine median {cos.median():.3f}; forward "
          f"translation / median depth {float(t_pred[:, 2].abs().median() / depth.median()):.4f} "
          f"(true {float(t_true[:, 2].abs().median() / gt_depth.median()):.4f})")


if __name__ == "__main__":
    main()
