# Smoke version of the pseudo-label recipe (sweeps/phantom/pseudo.yaml) at toy size: a wide-angle
# double-sphere phantom with an off-centre principal point, its depth and lumen hidden from training;
# the depth baseline, SoftEnNet on the baseline's pseudo-labels, and SoftEnNet on the true labels.
# The whole pipeline (render, three runs, the labels, the report) in well under 2 minutes on 2 cores.
name: smoke-pseudo
description: end-to-end check of run dependencies and pseudo-labels (not a result)
base:
  extends: cpu
  data:
    dataset: phantom
    phantom: {seed: 0, sequences: 3, frames: 12, size: 32, camera: double_sphere, fov_deg: 150,
              xi: 0.0, ds_alpha: 0.3, principal_offset: [0.08, 0.05]}
    height: 32
    width: 32
    max_eval_frames: 4
    train_labels: none           # frames only, as a user's video: no depth, lumen or pose in train/val
  train:
    epochs: 1
    batch_size: 2
    max_steps_per_epoch: 2
    checkpoint_every_steps: 1
    log_every_steps: 1
  eval: {batch_size: 4, best_metric: last}   # validation has no depth or lumen to select on
  device: cpu
variants:
  - label: softennet_pseudo      # listed first: the scheduler still trains its dependency first
    display: SoftEnNet (pseudo-labels)
    overrides: {data.lumen_labels: {from: baseline_depth, rule: depth_percentile, percentile: 95}}
  - label: baseline_depth
    display: Baseline Depth
    overrides: {model.tasks: [depth], model.pathway: none}
  - label: softennet_true
    display: SoftEnNet (true labels)
    overrides: {data.train_labels: dataset}
select: {metric: lumen_iou, mode: max}
report:
  title: Smoke sweep, pseudo-labels
  caption: the pseudo-label recipe at toy size on a double-sphere phantom (not a result)
  columns: [abs_rel, rmse, a1, lumen_iou, mean_iou]
resources: {num_cpus: 1, num_gpus: 0}
retries: 0
store: ../runs
