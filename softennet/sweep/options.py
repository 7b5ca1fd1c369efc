"""What the command line and the Python API change in the sweeps they load: ``--set`` items and
``--seeds`` parsed into the values of :class:`~softennet.sweep.spec.SweepOptions` (one parser for
both front ends)."""
from __future__ import annotations

import yaml

from softennet.errors import UserError


def parse_set(items) -> dict:
    """``["train.epochs=2", "model.tasks=[depth]"]`` -> ``{"train.epochs": 2, "model.tasks": ["depth"]}``
    (values parsed as YAML); a :class:`~softennet.errors.UserError` naming a malformed item."""
    out = {}
    for item in items or []:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise UserError(f"--set {item}: expected KEY=VALUE (a dotted configuration key, e.g. train.epochs=2)")
        try:
            out[key.strip()] = yaml.safe_load(text) if text.strip() else None
        except yaml.YAMLError as exc:
            raise UserError(f"--set {item}: the value is not valid YAML ({exc})") from None
    return out


def parse_seeds(text):
    """``"0,1,2"`` (``--seeds``) -> ``(0, 1, 2)``; None stays None; a :class:`~softennet.errors.UserError` otherwise."""
    if text is None:
        return None
    try:
        return tuple(int(s) for s in text.split(",") if s.strip())
    except ValueError:
        raise UserError(f"--seeds {text}: expected comma-separated integers, e.g. 0,1") from None


__all__ = ["parse_set", "parse_seeds"]
