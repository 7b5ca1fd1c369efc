# The paper's hyper-parameters (docs/method.md#training), for GPUs, on UCL 2019 (set data.root or SOFTENNET_UCL2019).
# PAC-alpha follows the paper's text literally: 1e-4 doubled every 5 epochs, capped at 1
# (over 40 epochs it ends at 1e-4 * 2**7 = 0.0128; see preset paper_alpha_to_one for a schedule that reaches 1).
data:
  dataset: ucl2019
  height: 256
  width: 256
  hflip: true
model:
  tasks: [depth, lumen]
  pathway: pac
loss:
  eta: 0.85
  sigma: [1.0, 0.5, 0.001]
  clip_percentile: 95
  scales: 4
  weighting: learned
alpha:
  mode: geometric
  start: 1.0e-4
  factor: 2.0
  period_epochs: 5
  cap: 1.0
optim:
  lr: 1.0e-4
  lr_milestones: [30]
  lr_gamma: 0.5
train:
  epochs: 40
  batch_size: 20
  eval_every_epochs: 1
  precision: auto  # bf16 on GPUs (and CPUs) that have it, fp16 with a gradient scaler on older GPUs
  compile: auto  # torch.compile where measured faster (docs/method.md#compilation): not measured on CUDA yet
# every row is scored with its last epoch's weights, as Monodepth2 evaluates: selecting on a
# validation metric would pick two-task runs by abs_rel and the lumen baseline by IoU, which biases
# the lumen columns (docs/method.md#departures-from-the-paper)
eval:
  best_metric: last
