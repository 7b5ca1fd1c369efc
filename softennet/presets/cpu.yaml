# CPU-sized: the phantom at 64x64, a few minutes on 2 cores. Same losses and networks as the paper,
# with two changes measured on this budget (see the alpha and eval keys below).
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
# the paper's literal schedule (1e-4 doubling every 5 of 40 epochs, ending at 0.0128) compressed to 6
# epochs: 1e-4 x 2.5 per epoch, ending at 0.0098. Raising alpha to 1 in a run this short wrecked
# the PAC run's depth (val abs_rel 0.254 at alpha 0.01 -> 0.302 at alpha 1, a constant's level;
# measured with model.pose_order: pair, before the pose learned the camera motion)
alpha:
  mode: geometric
  start: 1.0e-4
  factor: 2.5
  period_epochs: 1
  cap: 1.0
optim:
  lr: 3.0e-4
  lr_milestones: [5]
  lr_gamma: 0.5
# the last evaluation's checkpoint: selecting on validation abs_rel at this budget kept epoch-1
# checkpoints in every two-task phantom run, before the lumen head had learned (test lumen IoU 0;
# measured with model.pose_order: pair)
eval:
  best_metric: last
train:
  epochs: 6
  batch_size: 8
  max_steps_per_epoch: 50
  eval_every_epochs: 1
  checkpoint_every_steps: 50
  # bf16 autocast of the networks where the CPU has native bfloat16 (AVX512-BF16 / AMX), else fp32
  precision: auto
  # torch.compile of the networks and losses where measured faster (docs/method.md#compilation):
  # nowhere yet, so eager (0.96x on an AVX2 CPU in fp32); auto is not part of the run id, on / off are
  compile: auto
device: auto
