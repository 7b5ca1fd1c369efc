"""Metrics of trivial predictions on the test split of a sweep's data (the README's "constant" row).

Depth: a constant prediction (after the per-image median scaling of docs/method.md#depth-metrics it equals the median of
the ground truth); lumen: every pixel colon wall.
Usage: ``python scripts/trivial_baseline.py [SWEEP_SPEC | CONFIG]`` (a sweep file, a preset name or a
run's config.yaml; default sweeps/phantom/table1.yaml).
"""
import sys
import numpy as np, torch, json
from softennet.sweep.spec import load_sweep
from softennet.data.pairs import build_datasets
from softennet.evaluation.metrics import depth_metrics, IoUAccumulator
from softennet.config import load_config

source = sys.argv[1] if len(sys.argv) > 1 else "sweeps/phantom/table1.yaml"
try:
    cfg = load_sweep(source).variants[0].config
except Exception:  # not a sweep: a preset or a configuration file
    cfg = load_config(source)
ds = build_datasets(cfg.data, seed=cfg.seed)["test"]
acc = {}
iou = IoUAccumulator()
n = 0
from softennet.evaluation.metrics import _eval_indices
idx = _eval_indices(len(ds), cfg.data.max_eval_frames)
for i in idx:
    item = ds[i]
    gt = item["depth_target"][0].numpy()
    m = depth_metrics(np.ones_like(gt), gt)  # constant prediction, median-scaled
    for k, v in m.items():
        acc.setdefault(k, []).append(v)
    lab = item["lumen_target"]
    iou.update(torch.zeros_like(lab), lab)
    n += 1
out = {k: float(np.mean(v)) for k, v in acc.items()}
out.update(iou.compute() if hasattr(iou, "compute") else {})
out["n_frames"] = n
print(json.dumps(out, indent=1))
