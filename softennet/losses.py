"""SoftEnNet training losses (paper section III; docs/method.md#losses): pure term functions + one orchestrator.

The trainer calls exactly::

    losses = compute_losses(batch, outputs_t, outputs_s, T_t2s, loss_cfg, camera_model,
                            weighting=None, model_cfg=None)

- ``batch``: a collated :class:`~softennet.data.pairs.PairDataset` batch (docs/INTERFACES.md):
  ``target``, ``source`` (B, 3, H, W) in [0, 1]; ``lumen_target``, ``lumen_source`` (B, H, W) int64
  {0, 1}, -1 = unknown; ``cam`` (B, 6) for (H, W). Ground-truth ``T_t2s`` / depths are not used:
  training is self-supervised with the pose network, as in the paper.
- ``outputs_t`` / ``outputs_s``: the model's dicts for the target / source frame: ``disp`` (list of
  ``loss_cfg.scales`` or more tensors, ``disp[s]`` (B, 1, H/2^s, W/2^s) sigmoid outputs) when the depth
  task is on, ``lumen_logits`` (B, 2, H, W) when the lumen task is on. A task is on iff its key is there.
- ``T_t2s``: (B, 4, 4) predicted pose ``model.pose(target, source)``; None when depth is off.
- ``weighting``: a :class:`TaskWeighting` when ``loss_cfg.weighting == "learned"`` and both tasks are
  on. Its parameters must go into their own optimiser group with ``weight_decay=0`` (decay would pull
  rho to 0, i.e. force g = 1, which is not a prior of the method).
- ``model_cfg``: a :class:`~softennet.config.ModelConfig` giving ``min_depth`` / ``max_depth`` for the
  disparity-to-depth map (None: ``ModelConfig()``'s defaults).

Returns a dict of scalar tensors: ``total`` (the one to backpropagate) and, depending on what is on,
``depth`` (L_d), ``photometric`` (L_v' averaged over scales, before sigma), ``consistency`` (L_c),
``smoothness`` (L_e), ``valid_fraction`` (mean of V), ``lumen`` (L_l) and, with learned weighting,
``g1``, ``g2``; all but ``total`` are detached. A term that is switched off is absent (and
contributes nothing to ``total``).

Choices where the paper is silent (each documented at its function):

- every scale's disparity is upsampled (bilinear, ``align_corners=False``) to full resolution before
  depth conversion and warping (Monodepth2); smoothness uses the native-scale disparity with the target
  image area-downsampled to that scale, divided by 2^s (Monodepth2);
- the validity compare uses the channel-averaged L1 of both sides, the paper's ``|.|``;
- the clip threshold is the nearest-rank percentile over each image's valid pixels, detached;
- the occlusion weight M_o = 1 - DC is detached (see :func:`occlusion_weight`);
- masked means are per image (sum over V / |V|), then averaged over the batch; an image with an empty
  V contributes 0;
- L_l is the paper's literal sum over the two frames: CE(target) + CE(source), each a mean over its
  labelled pixels.

Everything is computed in float32 with autocast disabled, so AMP cannot overflow the loss.
"""
from __future__ import annotations

from typing import Optional

import kornia
import torch
import torch.nn.functional as F
from torch import nn

from softennet.config import ModelConfig
from softennet.geometry.depth import disp_to_depth
from softennet.geometry.warp import sample_at, view_synthesis

__all__ = [
    "l1_map",
    "box_ssim",
    "dssim_map",
    "photometric_map",
    "validity_mask",
    "percentile_threshold",
    "clip_loss",
    "depth_consistency",
    "occlusion_weight",
    "masked_mean",
    "normalised_inverse_depth",
    "smoothness_loss",
    "lumen_loss",
    "depth_scale_terms",
    "TaskWeighting",
    "build_weighting",
    "combine_tasks",
    "compute_losses",
]


# ---------------------------------------------------------------------------------------------
# shape checks


def _check_4d(name: str, t: torch.Tensor, channels: Optional[int] = None) -> None:
    if not torch.is_tensor(t):
        raise TypeError(f"{name}: expected a torch.Tensor, got {type(t).__name__}")
    if t.ndim != 4 or (channels is not None and t.shape[1] != channels):
        want = f"(B, {channels}, H, W)" if channels is not None else "(B, C, H, W)"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(t.shape)}")


def _check_same(name_a: str, a: torch.Tensor, name_b: str, b: torch.Tensor, dims=None) -> None:
    sa, sb = tuple(a.shape), tuple(b.shape)
    if dims is not None:
        sa, sb = tuple(a.shape[d] for d in dims), tuple(b.shape[d] for d in dims)
    if sa != sb:
        raise ValueError(f"{name_a} {tuple(a.shape)} and {name_b} {tuple(b.shape)} must have matching shapes")


# ---------------------------------------------------------------------------------------------
# photometric


def l1_map(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Channel-averaged absolute difference ``mean_c |a - b|``.

    Args:
        a, b: (B, C, H, W) float maps of one shape.

    Returns:
        (B, 1, H, W), the dtype of ``a``.

    Example:
        >>> l1_map(torch.ones(1, 3, 2, 2), torch.zeros(1, 3, 2, 2)).shape
        torch.Size([1, 1, 2, 2])
    """
    _check_4d("a", a)
    _check_same("a", a, "b", b)
    return (a - b).abs().mean(1, keepdim=True)


SSIM_WINDOWS = ("box", "gaussian")
SSIM_C1, SSIM_C2 = 0.01 ** 2, 0.03 ** 2  # for images in [0, 1] (data range 1)


def box_ssim(x: torch.Tensor, y: torch.Tensor, window: int = 3) -> torch.Tensor:
    """SSIM map of SfMLearner and Monodepth2: local statistics over a ``window`` x ``window`` box
    (a mean filter) on reflection-padded images (``reflect``: the edge pixel is not repeated),
    population (co)variances, ``C1 = 0.01^2``, ``C2 = 0.03^2``.

    Args:
        x, y: (B, C, H, W) images in [0, 1]; H, W > ``window // 2``.
        window: odd box size (3: the field's window).

    Returns:
        (B, C, H, W) float SSIM per pixel and channel, in [-1, 1].

    Example:
        >>> x = torch.rand(1, 3, 8, 8)
        >>> torch.allclose(box_ssim(x, x), torch.ones(1, 3, 8, 8))
        True
    """
    mean = lambda t: kornia.filters.box_blur(t, (window, window), border_type="reflect")
    mu_x, mu_y = mean(x), mean(y)
    sigma_x = mean(x * x) - mu_x * mu_x
    sigma_y = mean(y * y) - mu_y * mu_y
    sigma_xy = mean(x * y) - mu_x * mu_y
    num = (2 * mu_x * mu_y + SSIM_C1) * (2 * sigma_xy + SSIM_C2)
    den = (mu_x * mu_x + mu_y * mu_y + SSIM_C1) * (sigma_x + sigma_y + SSIM_C2)
    return num / den


def dssim_map(target: torch.Tensor, synth: torch.Tensor, ssim: str = "box", ssim_window: int = 3) -> torch.Tensor:
    """Per-pixel, channel-averaged ``clamp((1 - SSIM) / 2, 0, 1)``.

    Args:
        target, synth: (B, C, H, W) float images in [0, 1].
        ssim: ``"box"`` (:func:`box_ssim`, the default: the window of the works the paper follows) or
            ``"gaussian"`` (kornia's ``ssim_loss``: a Gaussian window of sigma 1.5, reflection
            padding, the same C1 and C2; about 2% off the box's loss on natural images).
        ssim_window: odd window size.

    Returns:
        (B, 1, H, W) float DSSIM in [0, 1].

    Example:
        >>> x = torch.rand(2, 3, 8, 8)
        >>> d = dssim_map(x, x)
        >>> d.shape, float(d.abs().max()) < 1e-6
        (torch.Size([2, 1, 8, 8]), True)
    """
    if ssim not in SSIM_WINDOWS:
        raise ValueError(f"ssim: expected one of {', '.join(SSIM_WINDOWS)}, got {ssim!r}")
    if ssim_window < 1 or ssim_window % 2 == 0:
        raise ValueError(f"ssim_window: expected a positive odd integer, got {ssim_window}")
    if ssim == "gaussian":
        # kornia's ssim_loss with reduction='none' is already clamp((1 - SSIM)/2, 0, 1), per channel
        return kornia.losses.ssim_loss(target, synth, ssim_window, reduction="none").mean(1, keepdim=True)
    return ((1 - box_ssim(target, synth, ssim_window)) / 2).clamp(0, 1).mean(1, keepdim=True)


def photometric_map(target: torch.Tensor, synth: torch.Tensor, eta: float = 0.85,
                    ssim_window: int = 3, ssim: str = "box") -> torch.Tensor:
    """Per-pixel L_v = eta * (1 - SSIM)/2 + (1 - eta) * |I_t - Î_t|, channel-averaged.

    Args:
        target: (B, C, H, W) I_t in [0, 1].
        synth: (B, C, H, W) Î_t, the source warped into the target view.
        eta: SSIM weight (paper: 0.85).
        ssim_window: odd SSIM window size (3).
        ssim: ``"box"`` (SfMLearner / Monodepth2's 3x3 mean window, the default) or ``"gaussian"``
            (kornia's, sigma 1.5); see :func:`dssim_map`.

    Returns:
        (B, 1, H, W) float loss map (unitless, in [0, 1] for images in [0, 1]).

    Example:
        >>> lv = photometric_map(torch.ones(1, 3, 4, 4), torch.zeros(1, 3, 4, 4))
        >>> lv.shape, round(float(lv.mean()), 4)  # DSSIM 0.5, L1 1: 0.85 * 0.5 + 0.15 * 1
        (torch.Size([1, 1, 4, 4]), 0.575)
    """
    _check_4d("target", target)
    _check_same("target", target, "synth", synth)
    dssim = dssim_map(target, synth, ssim, ssim_window)
    return eta * dssim + (1.0 - eta) * l1_map(target, synth)


def validity_mask(target: torch.Tensor, synth: torch.Tensor, source: torch.Tensor,
                  ego: Optional[torch.Tensor] = None, compare: bool = True) -> torch.Tensor:
    """V = M_ego * (|I_t - Î_t| < |I_t - I_s|), both sides channel-averaged L1 (the paper's |.|).

    The compare drops pixels the unwarped source explains at least as well as the warp (static
    pixels, no ego-motion, specular spots riding on the camera); ties are invalid (strict <).

    Args:
        target, synth, source: (B, C, H, W) I_t, Î_t, I_s.
        ego: (B, 1, H, W) M_ego in {0, 1}, or None to skip it.
        compare: False skips the compare (V = M_ego, or all ones).

    Returns:
        (B, 1, H, W) float mask in {0, 1} (the dtype of ``target``), carrying no gradient.

    Example:
        >>> t, s = torch.zeros(1, 3, 2, 2), torch.ones(1, 3, 2, 2)
        >>> validity_mask(t, t, s).flatten().tolist()  # the warp explains every pixel better
        [1.0, 1.0, 1.0, 1.0]
    """
    _check_4d("target", target)
    _check_same("target", target, "synth", synth)
    _check_same("target", target, "source", source)
    with torch.no_grad():
        v = torch.ones_like(target[:, :1])
        if compare:
            v = v * (l1_map(target, synth) < l1_map(target, source)).to(v.dtype)
        if ego is not None:
            _check_4d("ego", ego, 1)
            _check_same("ego", ego, "target", target, dims=(0, 2, 3))
            v = v * (ego > 0.5).to(v.dtype)
    return v


def percentile_threshold(loss: torch.Tensor, mask: torch.Tensor, percentile: float) -> torch.Tensor:
    """theta: each image's nearest-rank ``percentile`` of ``loss`` over the pixels where mask > 0.5.

    With the n valid values sorted ascending v_1 <= ... <= v_n, theta = v_k, k = ceil(p/100 * n)
    (at least 1), read off a sort of each image's values (``torch.quantile`` refuses inputs above
    2^24 elements; ``kthvalue`` takes one k for the whole batch, here each image has its own n).
    An image without valid pixels gets +inf (nothing to clip). Detached.

    Args:
        loss: (B, 1, H, W) float loss map.
        mask: (B, 1, H, W) float in {0, 1}, the pixels that count.
        percentile: in (0, 100].

    Returns:
        (B,) thresholds, the dtype of ``loss``.

    Example:
        >>> loss = torch.arange(1.0, 5.0).reshape(1, 1, 2, 2)
        >>> percentile_threshold(loss, torch.ones(1, 1, 2, 2), 50.0).tolist()
        [2.0]
    """
    _check_4d("loss", loss, 1)
    _check_same("loss", loss, "mask", mask)
    if not 0 < percentile <= 100:
        raise ValueError(f"percentile: expected a value in (0, 100], got {percentile}")
    with torch.no_grad():
        valid = mask.flatten(1) > 0.5
        vals = loss.flatten(1).masked_fill(~valid, float("inf"))
        n = valid.sum(1).double()
        k = torch.ceil(n * (percentile / 100.0) - 1e-9).clamp(min=1).long()
        # one batched sort instead of a kthvalue per image (one k per row): the k-th smallest of the
        # valid values is column k-1 of the sorted row, invalid ones (+inf) sort last
        theta = vals.sort(dim=1).values.gather(1, (k - 1).clamp(max=vals.shape[1] - 1)[:, None])[:, 0]
    return theta


def clip_loss(loss: torch.Tensor, mask: torch.Tensor, percentile: float) -> torch.Tensor:
    """min(L_v, theta) per image, theta = :func:`percentile_threshold` (detached).

    Args:
        loss: (B, 1, H, W) float loss map; mask: (B, 1, H, W) in {0, 1}; percentile: in (0, 100].

    Returns:
        (B, 1, H, W) clipped loss, the dtype of ``loss``.

    Example:
        >>> loss = torch.arange(1.0, 5.0).reshape(1, 1, 2, 2)
        >>> clip_loss(loss, torch.ones(1, 1, 2, 2), 50.0).flatten().tolist()
        [1.0, 2.0, 2.0, 2.0]
    """
    theta = percentile_threshold(loss, mask, percentile).view(-1, 1, 1, 1)
    # where(), not minimum(): a value equal to theta keeps its full gradient (minimum splits a tie)
    return torch.where(loss > theta, theta, loss)


# ---------------------------------------------------------------------------------------------
# depth consistency


def depth_consistency(depth_t_in_s: torch.Tensor, depth_s_sampled: torch.Tensor,
                      eps: float = 1e-7) -> torch.Tensor:
    """DC = |D̂_s^t - D̂_s| / (D̂_s^t + D̂_s) (Bian et al. 2021), in [0, 1] for positive depths.

    Args:
        depth_t_in_s: (B, 1, H, W) z of the target's points in the source frame, cm (D̂_s^t).
        depth_s_sampled: (B, 1, H, W) the source's predicted depth sampled at the projected
            coordinates, cm (D̂_s).

    Returns:
        (B, 1, H, W) float unitless map.

    Example:
        >>> depth_consistency(torch.full((1, 1, 1, 2), 3.0), torch.tensor([[[[1.0, 3.0]]]])).tolist()
        [[[[0.5, 0.0]]]]
    """
    _check_4d("depth_t_in_s", depth_t_in_s, 1)
    _check_same("depth_t_in_s", depth_t_in_s, "depth_s_sampled", depth_s_sampled)
    return (depth_t_in_s - depth_s_sampled).abs() / (depth_t_in_s + depth_s_sampled).clamp(min=eps)


def occlusion_weight(dc: torch.Tensor) -> torch.Tensor:
    """M_o = 1 - DC, detached, clamped to [0, 1].

    Args:
        dc: (B, 1, H, W) float depth consistency (:func:`depth_consistency`).

    Returns:
        (B, 1, H, W) weights in [0, 1], the dtype of ``dc``, carrying no gradient.

    Example:
        >>> occlusion_weight(torch.tensor([[[[0.25, 1.5]]]])).tolist()
        [[[[0.75, 0.0]]]]

    Detached on purpose: with gradient through M_o (as in Bian et al.'s code) the network lowers the
    photometric term by making depths *inconsistent* (raising DC), which L_c must then fight; as a
    fixed per-step weight M_o only down-weights the pixels that look occluded, which is its stated role.
    """
    return (1.0 - dc.detach()).clamp(0.0, 1.0)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Per-image mean of ``x`` over the mask (sum(x*V)/|V|), averaged over the batch.

    Args:
        x: (B, 1, H, W) float map.
        mask: (B, 1, H, W) float in {0, 1}; an image with an empty mask contributes 0.

    Returns:
        () scalar, the dtype of ``x``.

    Example:
        >>> x = torch.tensor([[[[1.0, 3.0]]], [[[5.0, 7.0]]]])
        >>> float(masked_mean(x, torch.tensor([[[[1.0, 1.0]]], [[[0.0, 0.0]]]])))
        1.0
    """
    _check_4d("x", x)
    _check_same("x", x, "mask", mask)
    num = (x * mask).flatten(1).sum(1)
    den = mask.flatten(1).sum(1).clamp(min=1.0)
    return (num / den).mean()


# ---------------------------------------------------------------------------------------------
# smoothness


def normalised_inverse_depth(depth: torch.Tensor) -> torch.Tensor:
    """D' = (1/D) / mean(1/D), the mean per image.

    Args:
        depth: (B, 1, H, W) float depth (cm), > 0.

    Returns:
        (B, 1, H, W) unitless, each image's mean 1, the dtype of ``depth``.

    Example:
        >>> normalised_inverse_depth(torch.tensor([[[[1.0, 2.0, 4.0, 4.0]]]])).flatten().tolist()
        [2.0, 1.0, 0.5, 0.5]
    """
    _check_4d("depth", depth, 1)
    inv = 1.0 / depth
    return inv / inv.mean((1, 2, 3), keepdim=True).clamp(min=1e-12)


def smoothness_loss(depth: torch.Tensor, image: torch.Tensor) -> torch.Tensor:
    """L_e = mean|dx D'| e^{-mean_c |dx I|} + mean|dy D'| e^{-mean_c |dy I|}, D' mean-normalised 1/D.

    kornia.losses.inverse_depth_smoothness_loss does the edge weighting (forward differences, each
    direction averaged over its own differences, the two directions summed) on the D' we pass.

    Args:
        depth: (B, 1, h, w) float depth (cm).
        image: (B, C, h, w) float in [0, 1], the same (h, w).

    Returns:
        () scalar, float.

    Example:
        >>> float(smoothness_loss(torch.ones(1, 1, 4, 4), torch.rand(1, 3, 4, 4)))
        0.0
    """
    _check_4d("depth", depth, 1)
    _check_4d("image", image)
    _check_same("depth", depth, "image", image, dims=(0, 2, 3))
    return kornia.losses.inverse_depth_smoothness_loss(normalised_inverse_depth(depth), image)


# ---------------------------------------------------------------------------------------------
# lumen


def _frame_ce(logits: torch.Tensor, labels: torch.Tensor, name: str) -> torch.Tensor:
    _check_4d(f"{name} logits", logits)
    if labels.ndim != 3 or tuple(labels.shape) != (logits.shape[0], *logits.shape[2:]):
        raise ValueError(f"{name} labels: expected shape {(logits.shape[0], *logits.shape[2:])} "
                         f"(B, H, W) to match logits {tuple(logits.shape)}, got {tuple(labels.shape)}")
    labels = labels.long()
    bad = (labels != -1) & ((labels < 0) | (labels >= logits.shape[1]))
    # not under torch.compile, where reading a tensor's value breaks the graph (cross_entropy still
    # rejects a label out of range there, in its own words)
    if not torch.compiler.is_compiling() and bool(bad.any()):
        raise ValueError(f"{name} labels: values must be -1 (unknown) or 0..{logits.shape[1] - 1}, "
                         f"got {sorted(set(labels[bad].tolist()))[:5]}")
    n = (labels != -1).sum()
    total = F.cross_entropy(logits, labels, ignore_index=-1, reduction="sum")
    return total / n.clamp(min=1).to(total.dtype)


def lumen_loss(logits_t: torch.Tensor, labels_t: torch.Tensor,
               logits_s: Optional[torch.Tensor] = None, labels_s: Optional[torch.Tensor] = None) -> torch.Tensor:
    """L_l = CE(S_t, Ŝ_t) + CE(S_s, Ŝ_s), each the mean over its labelled pixels (label -1 ignored).

    The paper sums the two frames' cross-entropies; a frame without any labelled pixel adds 0.

    Args:
        logits_t, logits_s: (B, K, H, W) float raw class scores.
        labels_t, labels_s: (B, H, W) int64 in {-1, 0..K-1}. The source pair may be omitted
            (target only).

    Returns:
        () scalar (nats), float.

    Example:
        >>> logits = torch.zeros(1, 2, 2, 2)  # both classes equally likely: log 2 per pixel
        >>> round(float(lumen_loss(logits, torch.tensor([[[0, 1], [-1, 1]]]))), 4)
        0.6931
    """
    loss = _frame_ce(logits_t, labels_t, "target")
    if logits_s is not None:
        if labels_s is None:
            raise ValueError("lumen_loss: logits_s given without labels_s")
        loss = loss + _frame_ce(logits_s, labels_s, "source")
    return loss


# ---------------------------------------------------------------------------------------------
# multi-task weighting


class TaskWeighting(nn.Module):
    """Learned homoscedastic task weights (Kendall et al. 2018) in the paper's form, g = exp(rho).

    total = 0.5 exp(-2 rho1) L_d + softplus(rho1) + 0.5 exp(-2 rho2) L_l + softplus(rho2),
    which equals the paper's L_d/(2 g1^2) + L_l/(2 g2^2) + log(1+g1) + log(1+g2) for every g > 0.
    rho is initialised to 0 (g = 1), held in float32 and clamped to [-rho_clamp, rho_clamp]: the
    forward projects the parameter itself back into the box (under no_grad) before using it, so a
    rho pushed past the bound by the optimiser is pulled back and keeps a gradient (a clamp inside
    the graph would give 0 gradient there and could leave rho stuck outside).
    Keep these parameters out of weight decay (their own optimiser group, ``weight_decay=0``).
    """

    def __init__(self, rho_clamp: float = 3.0):
        super().__init__()
        if not rho_clamp > 0:
            raise ValueError(f"rho_clamp: expected a positive number, got {rho_clamp}")
        self.rho_clamp = float(rho_clamp)
        self.rho = nn.Parameter(torch.zeros(2, dtype=torch.float32))

    def _rho(self) -> torch.Tensor:
        # project the parameter itself (no autograd clamp: its gradient is 0 at the bound, so a rho
        # sitting exactly on the bound could never come back)
        with torch.no_grad():
            self.rho.clamp_(-self.rho_clamp, self.rho_clamp)
        return self.rho.float()

    @property
    def g(self) -> torch.Tensor:
        """(2,) detached g1 (depth), g2 (lumen)."""
        return torch.exp(self.rho.detach().float().clamp(-self.rho_clamp, self.rho_clamp))

    def forward(self, loss_depth: torch.Tensor, loss_lumen: torch.Tensor) -> torch.Tensor:
        """Scalar total from the two scalar task losses (computed in float32)."""
        rho = self._rho()
        losses = torch.stack([loss_depth.float().reshape(()), loss_lumen.float().reshape(())])
        return (0.5 * torch.exp(-2.0 * rho) * losses + F.softplus(rho)).sum()


def build_weighting(loss_cfg, tasks) -> Optional[TaskWeighting]:
    """The learned task weighting a run trains.

    Args:
        loss_cfg: :class:`~softennet.config.LossConfig` (``weighting``, ``rho_clamp``).
        tasks: the model's tasks (``"depth"``, ``"lumen"``).

    Returns:
        a :class:`TaskWeighting` (its ``rho``: a (2,) float32 parameter) when
        ``loss_cfg.weighting`` is ``"learned"`` and ``tasks`` holds both depth and lumen, else None.
    """
    if loss_cfg.weighting == "learned" and {"depth", "lumen"} <= set(tasks):
        return TaskWeighting(rho_clamp=loss_cfg.rho_clamp)
    return None


def combine_tasks(loss_depth: Optional[torch.Tensor], loss_lumen: Optional[torch.Tensor], loss_cfg,
                  weighting: Optional[TaskWeighting] = None) -> torch.Tensor:
    """The total loss of the tasks that are on.

    Args:
        loss_depth, loss_lumen: () float scalars, or None for a task that is off (not both).
        loss_cfg: :class:`~softennet.config.LossConfig` (``weighting``, ``w_depth``, ``w_lumen``).
        weighting: the :class:`TaskWeighting` when ``loss_cfg.weighting`` is ``"learned"``.

    Returns:
        () scalar: a single task's loss unweighted; both: ``w_depth L_d + w_lumen L_l``, or the
        learned weighting's total.
    """
    if loss_depth is None and loss_lumen is None:
        raise ValueError("combine_tasks: no task loss (both depth and lumen are off)")
    if loss_lumen is None:
        return loss_depth
    if loss_depth is None:
        return loss_lumen
    if loss_cfg.weighting == "learned":
        if weighting is None:
            raise ValueError("loss.weighting is 'learned' but no TaskWeighting module was passed "
                             "(weighting=TaskWeighting(rho_clamp=loss_cfg.rho_clamp))")
        return weighting(loss_depth, loss_lumen)
    return loss_cfg.w_depth * loss_depth + loss_cfg.w_lumen * loss_lumen


# ---------------------------------------------------------------------------------------------
# depth: one scale, all scales


def depth_scale_terms(target: torch.Tensor, source: torch.Tensor, disp_t: torch.Tensor, disp_s: torch.Tensor,
                      T_t2s: torch.Tensor, cam: torch.Tensor, camera_model: str, loss_cfg, scale: int,
                      min_depth: float, max_depth: float) -> dict:
    """The depth-loss terms of one decoder scale.

    Args:
        target, source: (B, 3, H, W) float32 I_t, I_s in [0, 1].
        disp_t, disp_s: (B, 1, H/2^s, W/2^s) float32 sigmoid disparities of the two frames at this scale.
        T_t2s: (B, 4, 4) target -> source; cam: (B, 6) for (H, W); camera_model: model string.
        scale: s, the pyramid level (smoothness is divided by 2^s).
        min_depth, max_depth: the disparity-to-depth range (cm), ``model.min_depth/max_depth``.

    Returns:
        dict of () float32 scalars: ``photometric`` (L_v'), and ``consistency`` (L_c) / ``smoothness`` (L_e)
        when switched on, plus ``valid_fraction`` (mean of V, for diagnostics).
    """
    _check_4d("target", target, 3)
    _check_same("target", target, "source", source)
    _check_4d("disp_t", disp_t, 1)
    _check_same("disp_t", disp_t, "disp_s", disp_s)
    H, W = target.shape[-2:]
    up = lambda d: d if tuple(d.shape[-2:]) == (H, W) else F.interpolate(
        d, size=(H, W), mode="bilinear", align_corners=False)
    depth_t = disp_to_depth(up(disp_t), min_depth, max_depth)
    need_dc = loss_cfg.consistency or loss_cfg.occlusion_weight

    warp = view_synthesis(source, depth_t, T_t2s, cam, camera_model)
    synth = warp["image"]
    ego = warp["mask"] if loss_cfg.ego_mask else None
    V = validity_mask(target, synth, source, ego=ego, compare=loss_cfg.validity_mask)

    lv = photometric_map(target, synth, eta=loss_cfg.eta, ssim_window=loss_cfg.ssim_window, ssim=loss_cfg.ssim)
    if loss_cfg.clip:
        lv = clip_loss(lv, V, loss_cfg.clip_percentile)
    out = {"valid_fraction": V.mean()}
    dc = None
    if need_dc:
        depth_s = disp_to_depth(up(disp_s), min_depth, max_depth)
        dc = depth_consistency(warp["depth_in_source"], sample_at(depth_s, warp["coords"]))
    if loss_cfg.occlusion_weight:
        lv = occlusion_weight(dc) * lv
    out["photometric"] = masked_mean(lv, V)
    if loss_cfg.consistency:
        out["consistency"] = masked_mean(dc, V)
    if loss_cfg.smoothness:
        h, w = disp_t.shape[-2:]
        img = target if (h, w) == (H, W) else F.interpolate(target, size=(h, w), mode="area")
        out["smoothness"] = smoothness_loss(disp_to_depth(disp_t, min_depth, max_depth), img) / (2 ** scale)
    return out


def compute_losses(batch: dict, outputs_t: dict, outputs_s: dict, T_t2s: Optional[torch.Tensor], loss_cfg,
                   camera_model: str, weighting: Optional[TaskWeighting] = None,
                   model_cfg: Optional[ModelConfig] = None) -> dict:
    """All losses of one batch (the exact contract is in the module docstring).

    Args:
        batch: collated pairs: ``target``, ``source`` (B, 3, H, W) float in [0, 1]; ``cam`` (B, 6);
            ``lumen_target``, ``lumen_source`` (B, H, W) int64 in {-1, 0, 1}.
        outputs_t, outputs_s: the model's outputs for each frame: ``disp`` (list, ``disp[s]``
            (B, 1, H/2^s, W/2^s)) and/or ``lumen_logits`` (B, 2, H, W).
        T_t2s: (B, 4, 4) predicted target-to-source pose; None without the depth task.
        loss_cfg: :class:`~softennet.config.LossConfig`; camera_model: ``"pinhole"`` or
            ``"double_sphere"``; weighting: a :class:`TaskWeighting` for learned weighting;
            model_cfg: gives ``min_depth`` / ``max_depth`` (None: the defaults).

    Returns:
        dict of () float32 scalars: ``total`` (with the graph) and the detached terms that are on
        (``depth``, ``photometric``, ``consistency``, ``smoothness``, ``valid_fraction``, ``lumen``,
        ``g1``, ``g2``).
    """
    model_cfg = model_cfg if model_cfg is not None else ModelConfig()
    min_depth, max_depth = float(model_cfg.min_depth), float(model_cfg.max_depth)
    has_depth = "disp" in outputs_t
    has_lumen = "lumen_logits" in outputs_t
    if not (has_depth or has_lumen):
        raise ValueError("compute_losses: outputs_t has neither 'disp' nor 'lumen_logits'")
    for key in ("disp", "lumen_logits"):
        if (key in outputs_t) != (key in outputs_s):
            raise ValueError(f"compute_losses: '{key}' is in only one of outputs_t / outputs_s")

    out: dict = {}
    device_type = batch["target"].device.type
    with torch.autocast(device_type=device_type, enabled=False):
        loss_depth = loss_lumen = None
        if has_depth:
            if T_t2s is None:
                raise ValueError("compute_losses: the depth task is on but T_t2s (model.pose) is None")
            S = loss_cfg.scales
            if len(outputs_t["disp"]) < S:
                raise ValueError(f"loss.scales = {S} but the model gives {len(outputs_t['disp'])} disparity scales")
            target, source = batch["target"].float(), batch["source"].float()
            cam, T = batch["cam"].float(), T_t2s.float()
            sums: dict = {}
            loss_depth = 0.0
            sigma = loss_cfg.sigma
            for s in range(S):
                terms = depth_scale_terms(target, source, outputs_t["disp"][s].float(), outputs_s["disp"][s].float(),
                                          T, cam, camera_model, loss_cfg, s, min_depth, max_depth)
                loss_s = sigma[0] * terms["photometric"]
                if "consistency" in terms:
                    loss_s = loss_s + sigma[1] * terms["consistency"]
                if "smoothness" in terms:
                    loss_s = loss_s + sigma[2] * terms["smoothness"]
                loss_depth = loss_depth + loss_s / S
                for k, v in terms.items():
                    sums[k] = sums.get(k, 0.0) + v.detach() / S
            out.update(sums)
            out["depth"] = loss_depth
        if has_lumen:
            loss_lumen = lumen_loss(outputs_t["lumen_logits"].float(), batch["lumen_target"],
                                    outputs_s["lumen_logits"].float(), batch["lumen_source"])
            out["lumen"] = loss_lumen
        out["total"] = combine_tasks(loss_depth, loss_lumen, loss_cfg, weighting)
        if has_depth and has_lumen and loss_cfg.weighting == "learned":
            g = weighting.g
            out["g1"], out["g2"] = g[0], g[1]
    # logging copies are detached; only total carries the graph
    return {k: (v if k == "total" else v.detach()) for k, v in out.items()}
