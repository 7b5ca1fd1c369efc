"""Deployment: a trained run as an ONNX graph, and inference with it.

- :mod:`~softennet.deployment.export`: the verified ONNX export (``softennet export``)
- :mod:`~softennet.deployment.int8`: the int8 (QDQ) graph, calibrated on training frames
- :mod:`~softennet.deployment.graph_eval`: the exported graph's accuracy on the test split
- :mod:`~softennet.deployment.onnxrt`, :mod:`~softennet.deployment.onnx_profile`: onnxruntime
  sessions and their profiles
- :mod:`~softennet.deployment.predict`, :mod:`~softennet.deployment.pipeline`: ``softennet predict``
  on frames or a video, torch-free, with decoding, inference and writing overlapped

Nothing is imported here: ``softennet predict`` must not import torch.
"""
