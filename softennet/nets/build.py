"""Build a :class:`SoftEnNet` from a :class:`softennet.config.ModelConfig` (or its dict form)."""
from __future__ import annotations

from typing import Union

from softennet.config import ModelConfig, validate
from softennet.nets.softennet import InferenceModel, SoftEnNet, count_parameters

__all__ = ["build_model", "SoftEnNet", "InferenceModel", "count_parameters"]


def build_model(model_cfg: Union[ModelConfig, dict]) -> SoftEnNet:
    """The network a configuration describes: tasks, pathway kind/levels/directions, pretrained
    encoders (local file), depth range. Random initialisation follows torch's current RNG state.

    Args:
        model_cfg: a :class:`~softennet.config.ModelConfig` or its dict form.

    Returns:
        a :class:`SoftEnNet` (float32 parameters, train mode): ``model(image (B, 3, H, W))`` gives
        ``disp`` (list of (B, 1, H/2^s, W/2^s)) and/or ``lumen_logits`` (B, 2, H, W).
    """
    if isinstance(model_cfg, dict):
        model_cfg = validate({"model": model_cfg}, "<model config>").model
    if not isinstance(model_cfg, ModelConfig):
        raise TypeError(f"build_model: expected a ModelConfig or dict, got {type(model_cfg).__name__}")
    return SoftEnNet(
        tasks=model_cfg.tasks,
        pathway=model_cfg.pathway,
        pathway_levels=model_cfg.pathway_levels,
        pathway_directions=model_cfg.pathway_directions,
        pretrained=model_cfg.pretrained,
        min_depth=model_cfg.min_depth,
        max_depth=model_cfg.max_depth,
        pose_scale=model_cfg.pose_scale,
        pose_order=model_cfg.pose_order,
    )
