# CPU twin of the paper's Table III on the embedded phantom (base: sweeps/phantom/base.yaml).
# The base's schedule is compressed to the short run (1e-4 x10 per epoch, capped at 1), so it does
# reach 1; no extra schedule row is needed here.
name: phantom-table3
description: Ablation on the TFG PAC-alpha (phantom twin of paper Table III)
base: base.yaml
variants:
  - label: "alpha={alpha}"
    display: "{alpha}"
    paper_row: "{alpha}"
    overrides: {alpha.mode: fixed}
    grid:
      alpha.value: [0.0001, 0.001, 0.01, 0.1, 1.0]
  - label: softennet
    display: "0.0001 -> 1"
    paper_row: "0.0001 -> 1"
select: {metric: rmse, mode: min}
report:
  title: "Table III (phantom): PAC-alpha"
  caption: Ablation on the TFG PAC-alpha
  columns: [rmse, a1, lumen_iou, mean_iou]
  reference: table3
resources: {num_cpus: 1, num_gpus: 0}
retries: 1
store: runs
