"""The assembled multi-task network: depth and lumen sub-networks, pathways, shared-encoder pose.

Built by :meth:`SoftEnNet.from_config`; variants by configuration alone (``softennet.config.ModelConfig``):
- baseline depth: ``tasks: [depth], pathway: none``;  baseline lumen: ``tasks: [lumen], pathway: none``;
- simple pathways: ``pathway: conv``;  SoftEnNet: ``pathway: pac`` (both tasks).

The two decoders run in lockstep, coarse to fine (level 4 -> 0, see ``decoders.py``); at each
configured pathway level both compute their features, then exchange them through the pathways,
then the depth head of that level (levels 0..3) reads the refined depth features.
"""
from __future__ import annotations

from typing import Union

import torch
from torch import nn

from softennet.config import ModelConfig, validate
from softennet.geometry.depth import disp_to_depth
from softennet.geometry.pose import invert_pose
from softennet.nets.decoders import LEVELS, DepthDecoder, LumenDecoder
from softennet.nets.encoder import ResNetEncoder
from softennet.nets.pathways import CrossPathways
from softennet.nets.pose import PoseDecoder
from softennet.registry import NO_PATHWAY


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters of ``module``.

    Args:
        module: any ``nn.Module``; trainable_only: count only parameters with ``requires_grad``.

    Returns:
        int: the sum of the parameters' ``numel()`` (a weight (C_out, C_in, k, k) counts
        C_out * C_in * k * k).

    Example:
        >>> count_parameters(nn.Conv2d(2, 3, 3))  # (3, 2, 3, 3) weight + (3,) bias
        57
    """
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


class SoftEnNet(nn.Module):
    """forward(image (B, 3, H, W) in [0, 1], H and W multiples of 32) -> dict:
    - ``disp``: list of 4 tensors, ``disp[s]`` (B, 1, H/2^s, W/2^s) in (0, 1) (depth task);
    - ``lumen_logits``: (B, 2, H, W) (lumen task);
    - ``pose_features``: (B, 512, H/32, W/32), the depth encoder's last map, only with
      ``return_features=True`` (pass it to :meth:`pose` to avoid re-encoding a frame).
    """

    def __init__(self, config: ModelConfig):
        """The network ``config`` describes (build it with :meth:`from_config`). The configuration's
        own validation (:class:`softennet.config.ModelConfig`) holds every default and check; random
        initialisation follows torch's current RNG state (the module order below fixes its draws)."""
        super().__init__()
        if not isinstance(config, ModelConfig):
            raise TypeError(f"SoftEnNet: expected a ModelConfig, got {type(config).__name__} "
                            "(use SoftEnNet.from_config for a dict)")
        self.config = config
        self.pose_order = config.pose_order
        self.tasks = tuple(config.tasks)
        self.has_depth = "depth" in self.tasks
        self.has_lumen = "lumen" in self.tasks
        self.min_depth = float(config.min_depth)
        self.max_depth = float(config.max_depth)
        if self.has_depth:
            self.depth_encoder = ResNetEncoder(config.pretrained)
            self.depth_decoder = DepthDecoder(self.depth_encoder.num_ch_enc)
            self.pose_decoder = PoseDecoder(self.depth_encoder.num_ch_enc[-1], scale=config.pose_scale)
        if self.has_lumen:
            self.lumen_encoder = ResNetEncoder(config.pretrained)
            self.lumen_decoder = LumenDecoder(self.lumen_encoder.num_ch_enc)
        self.pathway_kind = config.pathway
        self.pathways: CrossPathways | None = None
        if config.pathway != NO_PATHWAY and config.pathway_levels and config.pathway_directions:
            self.pathways = CrossPathways(config.pathway, config.pathway_levels, config.pathway_directions)

    @classmethod
    def from_config(cls, model_config: Union[ModelConfig, dict]) -> "SoftEnNet":
        """The network a ``model`` configuration describes: tasks, pathway kind/levels/directions,
        pretrained encoders (local file), depth range, pose scale and order. A dict is validated as
        the ``model`` section of a configuration (its errors name ``model.<key>``)."""
        if isinstance(model_config, dict):
            model_config = validate({"model": model_config}, "<model config>").model
        return cls(model_config)

    # -- configuration ---------------------------------------------------------------------------
    def set_alpha(self, alpha: float) -> None:
        """Set PAC-alpha on every pathway (a no-op without pathways)."""
        if self.pathways is not None:
            self.pathways.set_alpha(alpha)

    @property
    def alpha(self) -> float | None:
        return None if self.pathways is None else float(self.pathways.alpha)

    # -- forward ---------------------------------------------------------------------------------
    def forward(self, image: torch.Tensor, return_features: bool = False) -> dict:
        feats_d = self.depth_encoder(image) if self.has_depth else None
        feats_l = self.lumen_encoder(image) if self.has_lumen else None
        x_d = feats_d[-1] if feats_d is not None else None
        x_l = feats_l[-1] if feats_l is not None else None
        disp: list[torch.Tensor | None] = [None] * 4
        for level in LEVELS:
            if x_d is not None:
                x_d = self.depth_decoder.step(level, x_d, feats_d)
            if x_l is not None:
                x_l = self.lumen_decoder.step(level, x_l, feats_l)
            if self.pathways is not None:
                x_d, x_l = self.pathways(level, x_d, x_l)
            if x_d is not None and level < 4:
                disp[level] = self.depth_decoder.head(level, x_d)
        out: dict = {}
        if self.has_depth:
            out["disp"] = disp
            if return_features:
                out["pose_features"] = feats_d[-1]
        if self.has_lumen:
            out["lumen_logits"] = self.lumen_decoder.head(0, x_l)
        return out

    def pose(self, target: torch.Tensor, source: torch.Tensor, target_features: torch.Tensor | None = None,
             source_features: torch.Tensor | None = None,
             source_after: torch.Tensor | None = None) -> torch.Tensor:
        """T_{t->s} (B, 4, 4) from two frames (B, 3, H, W), through the shared depth encoder. Pass the
        ``pose_features`` of :meth:`forward` to reuse an encoding already computed.

        ``source_after`` (B,) bool: whether each source frame comes after its target in time (the
        dataset's ``source_after``). With ``pose_order`` "temporal" (Monodepth2) the decoder reads every
        pair as (earlier, later) and predicts T_{earlier->later}; where the source is the earlier frame
        that is T_{s->t}, inverted here to T_{t->s}. So the network predicts the forward motion in every
        pair instead of having to tell its direction from the images. ``None``, or ``pose_order``
        "pair", reads (target, source) as given.
        """
        if not self.has_depth:
            raise RuntimeError("pose: the model has no depth task (pose shares the depth encoder)")
        f_t = target_features if target_features is not None else self.depth_encoder(target)[-1]
        f_s = source_features if source_features is not None else self.depth_encoder(source)[-1]
        if source_after is None or self.pose_order == "pair":
            return self.pose_decoder.matrix(f_t, f_s)
        flags = torch.as_tensor(source_after, device=f_t.device)
        if flags.numel() != f_t.shape[0]:
            raise ValueError(f"pose: source_after must hold one flag per pair ({f_t.shape[0]}), "
                             f"got shape {tuple(flags.shape)}")
        after = flags.to(torch.bool).reshape(-1)
        a4 = after.view(-1, 1, 1, 1)
        earlier = torch.where(a4, f_t, f_s)
        later = torch.where(a4, f_s, f_t)
        T_forward = self.pose_decoder.matrix(earlier, later)  # T_{earlier -> later}, float32
        with torch.autocast(device_type=T_forward.device.type, enabled=False):  # geometry stays float32
            return torch.where(after.view(-1, 1, 1), T_forward, invert_pose(T_forward))

    def depth(self, disp: torch.Tensor) -> torch.Tensor:
        """Disparity -> depth (cm) with this model's min/max depth."""
        return disp_to_depth(disp, self.min_depth, self.max_depth)


class InferenceModel(nn.Module):
    """Export wrapper: forward(image (B, 3, H, W) in [0, 1]) -> (depth (B, 1, H, W) cm,
    lumen probabilities (B, 2, H, W), softmax over classes). No pose.

    For a single-task model the tuple holds only that task's output; ``output_names`` lists what is
    returned, in order (``("depth", "lumen")`` for the full model).
    """

    def __init__(self, model: SoftEnNet):
        super().__init__()
        self.model = model
        names = []
        if model.has_depth:
            names.append("depth")
        if model.has_lumen:
            names.append("lumen")
        self.output_names = tuple(names)

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out = self.model(image)
        result = []
        if self.model.has_depth:
            result.append(self.model.depth(out["disp"][0]))
        if self.model.has_lumen:
            result.append(torch.softmax(out["lumen_logits"], dim=1))
        return tuple(result)
