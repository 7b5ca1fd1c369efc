# Base configuration of the CPU-sized phantom sweeps (a config file, not a sweep: the tables extend
# it). Every budget key lives here, so the three tables stay comparable and their shared SoftEnNet
# run is one run. Budget: 150 steps of 8 pairs (1,200 training pairs per run) in bf16 where the CPU
# has it (train.precision auto, from the cpu preset); the three phantom tables with three seeds
# (42 runs) estimated at about 55 minutes on 2 idle Xeon cores with AMX (two workers, one thread
# each) from `python -m benchmarks --only train overhead`. Measured on a 2-core AMD EPYC with AVX2 only
# (fp32, no native bf16), one thread per run, two workers, 2026-12-24: depth baseline 172-228 s, lumen
# baseline 128-136 s, two-task runs 275-356 s (437-697 s while other work shared the cores), 122
# minutes for the 42 runs. The model, loss and
# PAC-alpha schedule come from the cpu preset.
extends: cpu
data:
  dataset: phantom
  # Train on S1-S7, validate on S8, test on S9-S17: nine held-out sequences, one per material x
  # lighting combination (the phantom cycles the 3 x 3 combinations over the sequences, so any nine
  # consecutive ones cover them all), 360 test frames, every one evaluated (max_eval_frames: the test
  # split's 9 x 40; validation keeps its 40). The claims and the README rest on this test split
  # (docs/method.md, "The embedded phantom"). Rendering the 8 extra sequences costs about 2 s each,
  # once per cache; the training data (S1-S7) is the same as with 9 sequences.
  phantom: {seed: 0, sequences: 17, frames: 40, size: 64, camera: pinhole}
  val_sequences: [S8]
  test_sequences: [S9, S10, S11, S12, S13, S14, S15, S16, S17]
  height: 64
  width: 64
  max_eval_frames: 360
train:
  epochs: 5
  batch_size: 8
  max_steps_per_epoch: 30
  eval_every_epochs: 2
  checkpoint_every_steps: 30
optim: {lr: 3.0e-4, lr_milestones: [4], lr_gamma: 0.5}
device: cpu
