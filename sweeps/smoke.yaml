# Smoke sweep: four tiny variants (32 px phantom, one epoch of 2 steps) that run end to end in well
# under 2 minutes on 2 CPU cores. The phantom is rendered into the cache on first use.
name: smoke
description: end-to-end check of the sweep machinery (not a result)
base:
  extends: cpu
  data:
    dataset: phantom
    phantom: {seed: 0, sequences: 3, frames: 12, size: 32, camera: pinhole}
    height: 32
    width: 32
    max_eval_frames: 4
  train:
    epochs: 1
    batch_size: 2
    max_steps_per_epoch: 2
    checkpoint_every_steps: 1
    log_every_steps: 1
  eval: {batch_size: 4}
  device: cpu
variants:
  - label: baseline_depth
    display: Baseline Depth
    overrides: {model.tasks: [depth], model.pathway: none}
  - label: baseline_lumen
    display: Baseline Lumen
    overrides: {model.tasks: [lumen], model.pathway: none}
  - label: simple_pathways
    display: Simple Pathways
    overrides: {model.pathway: conv}
  - label: softennet
    display: SoftEnNet
select: {metric: abs_rel, mode: min}
report:
  title: Smoke sweep
  caption: four tiny variants on the phantom (not a result)
  columns: [abs_rel, rmse, a1, lumen_iou, mean_iou]
resources: {num_cpus: 1, num_gpus: 0}
retries: 0
store: ../runs
