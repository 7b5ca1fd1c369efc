# Does bf16 training change the result? The cpu preset (SoftEnNet with PAC pathways and learned task
# weights, 64x64 phantom, 300 steps of 8 pairs) trained in fp32 and in bf16 (autocast of the networks
# only; the losses, view synthesis, task weights, optimiser and evaluation stay in fp32), three seeds
# each. The claim is written as "bf16 beats fp32" so that the report's paired bootstrap gives the
# difference bf16 - fp32 with its 95% CI for each metric: `inconclusive` there means the two are not
# told apart at these seeds, which is what a precision change should give. About 20 minutes on 2 cores.
name: phantom-precision
description: fp32 against bf16 training of the cpu preset, three seeds each
base:
  extends: cpu
  device: cpu
seeds: [0, 1, 2]
variants:
  - label: fp32
    display: fp32
    overrides: {train.precision: fp32}
  - label: bf16
    display: bf16 (autocast)
    overrides: {train.precision: bf16}
claims:
  - name: bf16 training differs from fp32
    better: bf16
    than: fp32
    metrics: [abs_rel, rmse, a1, lumen_iou, mean_iou, photometric]
    primary: abs_rel          # the depth headline; equivalence is the expected answer, the others are secondary
    margin: 0.01              # as the depth claims': a precision change smaller than this does not matter here
select: {metric: abs_rel}
report:
  title: "Training precision (phantom): fp32 against bf16"
  caption: The cpu preset trained in fp32 and in bf16, three seeds each, evaluated in fp32
  columns: [abs_rel, sq_rel, rmse, rmse_log, a1, lumen_iou, mean_iou, photometric]
resources: {num_cpus: 1, num_gpus: 0}
retries: 1
store: ../../runs
