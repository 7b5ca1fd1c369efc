# The paper preset with a PAC-alpha schedule that does reach 1 in 40 epochs:
# 1e-4 multiplied by 10 every 5 epochs (1e-4, 1e-3, 1e-2, 0.1, 1 from epoch 20 on).
extends: paper
alpha:
  mode: geometric
  start: 1.0e-4
  factor: 10.0
  period_epochs: 5
  cap: 1.0
