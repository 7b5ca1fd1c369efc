# CPU-sized: the phantom at 64x64, a few minutes on 2 cores. Same losses and networks as the paper;
# the PAC-alpha schedule is compressed to the shorter run (1e-4 -> 1 by x10 per epoch).
data:
  dataset: phantom
  phantom: {seed: 0, sequences: 9, frames: 60, size: 64, camera: pinhole}
  height: 64
  width: 64
  hflip: true
  max_eval_frames: 120
model:
  tasks: [depth, lumen]
  pathway: pac
loss:
  weighting: learned
alpha:
  mode: geometric
  start: 1.0e-4
  factor: 10.0
  period_epochs: 1
  cap: 1.0
optim:
  lr: 3.0e-4
  lr_milestones: [5]
  lr_gamma: 0.5
train:
  epochs: 6
  batch_size: 8
  max_steps_per_epoch: 50
  eval_every_epochs: 1
  checkpoint_every_steps: 50
device: auto
