# Table I of the paper: baselines, simple pathways and SoftEnNet on UCL 2019 (GPU scale).
name: paper-table1
description: Quantitative study of SoftEnNet on UCL 2019 synthetic data (paper Table I)
base: base.yaml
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
  title: "Table I: SoftEnNet on UCL 2019"
  caption: Quantitative study of SoftEnNet on UCL 2019 synthetic data
  columns: [abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3, lumen_iou, mean_iou]
  reference: table1
claims:                       # the paper's claims 1 and 2, tested by the report (docs/verdicts.md)
  - name: the pathways beat the depth baseline
    better: [simple_pathways, softennet]
    than: baseline_depth
    metrics: [abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3]
    primary: abs_rel          # as sweeps/phantom/table1.yaml; no margin: no seed spread measured on this data yet
  - name: the pathways beat the lumen baseline
    better: [simple_pathways, softennet]
    than: baseline_lumen
    metrics: [lumen_iou, mean_iou]
    primary: lumen_iou        # as sweeps/phantom/table1.yaml; no margin: no seed spread measured on this data yet
  - name: PAC beats simple pathways
    better: softennet
    than: simple_pathways
    metrics: [abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3, lumen_iou, mean_iou]
    primary: abs_rel          # as sweeps/phantom/table1.yaml; no margin: no seed spread measured on this data yet
resources: {num_cpus: 4, num_gpus: 1}
retries: 1
store: ../../runs
