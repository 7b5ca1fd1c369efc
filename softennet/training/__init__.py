"""Training: one configuration trained into one run directory.

- :mod:`~softennet.training.train`: the trainer (``train(config, run_dir)``), the only place that steps an optimiser
- :mod:`~softennet.training.pseudo`: the pseudo-labels a lumen run trains on, made from a depth run
- :mod:`~softennet.training.compile`: whether ``torch.compile`` wraps a training step
- :mod:`~softennet.training.tblog`: the TensorBoard event files

The checkpoint format (:mod:`softennet.checkpoint`), the device choice (:mod:`softennet.device`) and
the training precision (:mod:`softennet.precision`) stay at the top level: evaluation, export and
the environment record read them too. Nothing is imported here.
"""
