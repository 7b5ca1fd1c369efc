# A twin of the paper's Colon Training Model (CTM) recipe on the embedded phantom: video with no ground
# truth from a wide-angle camera whose principal point is off-centre. The phantom renders a double-sphere
# camera with a 150 deg horizontal field of view (xi 0, alpha 0.3: the default xi 0.4 / alpha 0.55 cannot
# reach 150 deg with a z-depth for every pixel) and its principal point shifted by (0.08, 0.05) of the
# image size; its depth, lumen and poses are hidden from training (data.train_labels: none). The recipe:
# the depth baseline, self-supervised on the frames; its predicted depth gives lumen pseudo-labels (at or
# beyond each frame's 95th percentile); SoftEnNet trains on the frames with those labels. Beside them,
# the same SoftEnNet on the phantom's true lumen labels. Every test metric is measured on the hidden
# ground truth of the nine test sequences; the report adds the pseudo-labels' IoU against the true lumen.
# Budget: the phantom tables' (sweeps/phantom/base.yaml: 5 epochs of 30 steps of 8 pairs). Measured
# with --workers 2 on a 2-core AMD EPYC (AVX2, so fp32), three seeds: depth 193-251 s, each SoftEnNet
# 312-494 s (the slower ones while profiling shared the cores), 25.6 min for the whole reproduce of
# 9 runs. One command: softennet reproduce --sweeps
# sweeps/phantom/pseudo.yaml --out reports/phantom-pseudo
name: phantom-pseudo
description: The paper's pseudo-label recipe for unlabelled video, on a CTM-like double-sphere phantom
seeds: [0, 1, 2]             # every row at three seeds: fewer give no verdict (docs/verdicts.md)
base:
  extends: base.yaml
  data:
    # 17 sequences: the split of base.yaml (train S1-S7, val S8, test S9-S17, every combination)
    phantom: {seed: 0, sequences: 17, frames: 40, size: 64, camera: double_sphere, fov_deg: 150,
              xi: 0.0, ds_alpha: 0.3, principal_offset: [0.08, 0.05]}
    train_labels: none           # the frames only, as a user's video: no depth, lumen or pose in train/val
  eval: {best_metric: last}      # validation has no depth or lumen to select a checkpoint on
variants:
  - label: baseline_depth
    display: Baseline Depth
    overrides: {model.tasks: [depth], model.pathway: none}
  - label: softennet_pseudo
    display: SoftEnNet (pseudo-labels)
    overrides: {data.lumen_labels: {from: baseline_depth, rule: depth_percentile, percentile: 95}}
  - label: softennet_true
    display: SoftEnNet (true labels)
    overrides: {data.train_labels: dataset}
select: {metric: lumen_iou, mode: max}
report:
  title: "Pseudo-labels (phantom, CTM-like camera)"
  caption: The paper's recipe for unlabelled video on a 150 deg double-sphere phantom with an off-centre principal point, ground truth hidden from training and used only for testing
  columns: [abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3, lumen_iou, mean_iou]
claims:                          # tested by the report on the per-frame test metrics (docs/verdicts.md)
  - name: true labels beat pseudo-labels       # what the recipe gives up for having no ground truth
    better: softennet_true
    than: softennet_pseudo
    metrics: [lumen_iou, mean_iou]
    primary: lumen_iou        # the labels are lumen labels: what they change first is the lumen IoU
    margin: 0.03              # ~4% of lumen IoU 0.7-0.8, about the seed sd of a paired difference (0.032)
  - name: SoftEnNet on pseudo-labels beats the depth baseline   # the paper's symbiosis, without labels
    better: softennet_pseudo
    than: baseline_depth
    metrics: [abs_rel, rmse, a1]
    primary: abs_rel          # scale-free, the paper's first depth column; rmse and a1 are secondary
    margin: 0.01              # ~8% of abs_rel 0.12-0.14 here, 1.5x the seed sd of a paired difference (0.0065)
resources: {num_cpus: 1, num_gpus: 0}
retries: 1
store: ../../runs
