# CPU twin of the paper's Table I on the embedded phantom (base: sweeps/phantom/base.yaml).
name: phantom-table1
description: Quantitative study of SoftEnNet on the phantom (CPU twin of paper Table I)
base: base.yaml
seeds: [0, 1, 2]             # every row at three seeds: the tables show mean ± std and CIs
variants:
  - label: baseline_depth
    display: Baseline Depth
    paper_row: Baseline Depth
    overrides: {model.tasks: [depth], model.pathway: none}
  - label: baseline_lumen
    display: Baseline Lumen
    paper_row: Baseline Lumen
    overrides: {model.tasks: [lumen], model.pathway: none}
  - label: simple_pathways
    display: Simple Pathways
    paper_row: Simple Pathways
    overrides: {model.pathway: conv}
  - label: softennet          # learned task weights, PAC-alpha schedule: the same run in Tables I-III
    display: SoftEnNet
    paper_row: SoftEnNet
select: {metric: abs_rel, mode: min}
report:
  title: "Table I (phantom): SoftEnNet"
  caption: Quantitative study of SoftEnNet on the embedded colon phantom (CPU budget)
  columns: [abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3, lumen_iou, mean_iou]
  reference: table1
claims:                       # the paper's claims 1 and 2, tested by the report (docs/verdicts.md)
  - name: the pathways beat the depth baseline
    better: [simple_pathways, softennet]
    than: baseline_depth
    metrics: [abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3]
    primary: abs_rel          # scale-free, the paper's first depth column; the others are secondary
    margin: 0.01              # ~8% of abs_rel 0.12-0.14 here, 1.5x the seed sd of a paired difference (0.0065)
  - name: the pathways beat the lumen baseline
    better: [simple_pathways, softennet]
    than: baseline_lumen
    metrics: [lumen_iou, mean_iou]
    primary: lumen_iou        # the segmented class; mean IoU adds the wall, which every row gets nearly right
    margin: 0.03              # ~4% of lumen IoU 0.79-0.83 here, about the seed sd of a paired difference (0.032)
  - name: PAC beats simple pathways
    better: softennet
    than: simple_pathways
    metrics: [abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3, lumen_iou, mean_iou]
    primary: abs_rel          # PAC steers the depth decoder by the lumen features: depth is what it claims to improve
    margin: 0.01              # as for the depth baseline: ~8% of abs_rel, 1.5x its seed sd (0.0065)
resources: {num_cpus: 1, num_gpus: 0}
retries: 1
store: ../../runs
