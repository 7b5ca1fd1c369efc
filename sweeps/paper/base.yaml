# Base configuration of the paper-scale sweeps (a config file, not a sweep: the tables extend it).
# The paper's hyper-parameters (preset `paper`: 40 epochs, batch 20, 256x256, alpha doubled every
# 5 epochs as the paper's text says) on UCL 2019. The data folder comes from the environment variable
# SOFTENNET_UCL2019, or from `softennet sweep run ... --data-root DIR` (data.root is not part of a
# run's id, so either way the ids are the same).
extends: paper
data:
  dataset: ucl2019
  root: ${SOFTENNET_UCL2019}
device: auto
