# Does a compiled training step change the result? The main job's SoftEnNet run (base.yaml: PAC
# pathways, learned task weights, 64x64 phantom, 150 steps of 8 pairs), in fp32, trained eager
# (train.compile: off) and compiled with torch.compile / inductor (train.compile: on), seeds 0-2
# declared. Compilation only changes float rounding (fused passes, another summation order), so the
# two should agree within seed noise. An explicit on / off is part of the run id (train.compile auto
# is not), so the two rows are two runs. The claim's primary comparison is compiled - eager on
# abs_rel, with the seed-level t interval; the hoped-for verdict is `equivalent`: the two one-sided t
# tests put the difference inside +-0.01 abs_rel (docs/verdicts.md). The other metrics are secondary.
# At 3 seeds a paired spread like two seeds' (sd 0.006-0.009) cannot give `equivalent` at that
# margin, so run it until decided (2 runs a round, about 5 minutes each with two workers on a 2-core
# AMD EPYC, AVX2, fp32; the first compiled run also fills the inductor cache, reports/phantom-compile/TRAINING.md):
#   softennet sweep run sweeps/phantom/compile.yaml --until-decided --max-seeds 10 --workers 2
#   softennet report sweeps/phantom/compile.yaml --out reports/phantom-compile
name: phantom-compile
description: eager against compiled (torch.compile) training of the main job's SoftEnNet run, paired over seeds
base: base.yaml
seeds: [0, 1, 2]
variants:
  - label: eager
    display: eager
    overrides: {train.precision: fp32, train.compile: "off"}
  - label: compiled
    display: compiled (torch.compile)
    overrides: {train.precision: fp32, train.compile: "on"}
claims:
  - name: compiled training differs from eager
    better: compiled
    than: eager
    metrics: [abs_rel, rmse, a1, lumen_iou, mean_iou, photometric]
    primary: abs_rel          # scale-free, the paper's first depth column; the others are secondary
    margin: 0.01              # ~8% of abs_rel 0.12-0.14, 1.5x the seed sd of a paired difference (0.0065)
select: {metric: abs_rel}
report:
  title: "Compiled training (phantom): eager against torch.compile"
  caption: The main job's SoftEnNet run trained eager and compiled at the same seeds, fp32, evaluated eager
  columns: [abs_rel, sq_rel, rmse, rmse_log, a1, lumen_iou, mean_iou, photometric]
resources: {num_cpus: 1, num_gpus: 0}
retries: 1
store: ../../runs
