"""ResNet18 encoder (torchvision) returning five feature maps, as in Monodepth2.

forward(image (B, 3, H, W) in [0, 1]) -> list of 5 tensors:
    [0] (B,  64, H/2,  W/2)   conv1 + bn + relu
    [1] (B,  64, H/4,  W/4)   maxpool + layer1
    [2] (B, 128, H/8,  W/8)   layer2
    [3] (B, 256, H/16, W/16)  layer3
    [4] (B, 512, H/32, W/32)  layer4
The input is normalised inside as (x - 0.45) / 0.225. H and W must be multiples of 32.
"""
from __future__ import annotations

from pathlib import Path

import torch
import torchvision
from torch import nn

from softennet.errors import UserError

ENCODER_CHANNELS = (64, 64, 128, 256, 512)
TORCHVISION_WEIGHTS = "torchvision"  # model.pretrained value meaning torchvision's ImageNet weights


class PretrainedWeightsError(UserError):
    """A pretrained-weights file that is missing, unreadable or does not fit a ResNet18."""


def load_resnet18_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """Read a torchvision ``resnet18`` state_dict file (``fc.*`` keys optional) and check its keys and
    shapes against torchvision's ResNet18 (weights-only: the file cannot run code).

    Args:
        path: the ``.pth`` file of the state_dict (or of ``{"state_dict": ...}``).

    Returns:
        {parameter name: tensor of torchvision's shape}, e.g. ``conv1.weight`` (64, 3, 7, 7) float.

    Raises:
        PretrainedWeightsError: naming the file and what is wrong (missing, unreadable, keys or
            shapes that do not fit).
    """
    path = Path(path).expanduser()
    if not path.is_file():
        raise PretrainedWeightsError(f"{path}: pretrained weights file does not exist "
                                     "(model.pretrained expects a local torchvision resnet18 state_dict)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # pickle/zip errors of many kinds
        raise PretrainedWeightsError(f"{path}: cannot be read as a torch state_dict: {exc}") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise PretrainedWeightsError(f"{path}: expected a mapping of parameter names to tensors "
                                     f"(a resnet18 state_dict), got {type(state).__name__}")
    reference = torchvision.models.resnet18(weights=None).state_dict()
    wanted = {k: v for k, v in reference.items() if not k.startswith("fc.")}
    missing = sorted(set(wanted) - set(state))
    unexpected = sorted(set(state) - set(reference))
    if missing or unexpected:
        raise PretrainedWeightsError(
            f"{path}: not a torchvision resnet18 state_dict: "
            f"missing keys {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected keys {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}")
    bad = [f"{k} {tuple(state[k].shape)} (expected {tuple(v.shape)})"
           for k, v in wanted.items() if state[k].shape != v.shape]
    if bad:
        raise PretrainedWeightsError(f"{path}: shape mismatch: {', '.join(bad[:5])}")
    return {k: state[k] for k in wanted}


def _torchvision_imagenet_resnet18():
    """torchvision's own ImageNet weights (downloaded into the torch hub cache on first use)."""
    try:
        return torchvision.models.resnet18(weights=torchvision.models.ResNet18_Weights.IMAGENET1K_V1)
    except Exception as exc:  # no network, proxy, corrupt cache...
        raise PretrainedWeightsError(
            f"model.pretrained: {TORCHVISION_WEIGHTS!r}: cannot get torchvision's ImageNet resnet18 weights "
            f"({exc}); download them where a network is reachable and pass the file path instead") from None


class ResNetEncoder(nn.Module):
    """ResNet18 feature pyramid. ``pretrained``: None for random initialisation, a path to a local
    ImageNet state_dict (torchvision resnet18 keys), or ``"torchvision"`` for torchvision's own
    ImageNet weights (needs the network or a filled torch hub cache)."""

    num_ch_enc = ENCODER_CHANNELS

    def __init__(self, pretrained: str | Path | None = None):
        super().__init__()
        if pretrained is not None and str(pretrained) == TORCHVISION_WEIGHTS:
            net = _torchvision_imagenet_resnet18()
        else:
            net = torchvision.models.resnet18(weights=None)
            if pretrained is not None:
                state = load_resnet18_state_dict(pretrained)
                net.load_state_dict(state, strict=False)  # fc.* is unused; all other keys checked above
        self.conv1, self.bn1, self.relu, self.maxpool = net.conv1, net.bn1, net.relu, net.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = net.layer1, net.layer2, net.layer3, net.layer4

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"encoder: expected an image (B, 3, H, W), got shape {tuple(image.shape)}")
        if not torch.jit.is_tracing() and (image.shape[-2] % 32 or image.shape[-1] % 32):
            raise ValueError(f"encoder: H and W must be multiples of 32, got {tuple(image.shape[-2:])}")
        x = (image - 0.45) / 0.225
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]
