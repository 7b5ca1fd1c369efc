"""Evaluation: what a model scores on a split, and the files that hold it.

- :mod:`~softennet.evaluation.metrics`: the metrics over a split's frames (torch), per frame and per split
- :mod:`~softennet.evaluation.reductions`: how per-frame values become a split value (the registry's ``reduce``)
- :mod:`~softennet.evaluation.frames_csv`: the per-frame table ``metrics_frames.csv`` (no torch)
- :mod:`~softennet.evaluation.run_eval`: re-evaluating a finished run's checkpoint
- :mod:`~softennet.evaluation.eval_data`: evaluating a run on another data set

Nothing is imported here: importing the package stays light.
"""
