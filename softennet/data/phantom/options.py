"""Rendering options of the phantom, their validation, their content hash and the camera they imply.

No torch here: ``softennet data phantom --help`` and the config layer import this module.
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, fields
from typing import Optional

from softennet.errors import UserError

# Bumped whenever the renderer's output for the same options changes (invalidates caches).
RENDER_VERSION = 2
DEFAULT_FOV = {"pinhole": 90.0, "double_sphere": 120.0}  # per camera model the phantom renders
CAMERAS = tuple(DEFAULT_FOV)  # of softennet.registry.CAMERAS (tests/test_registry.py)


class PhantomOptionsError(UserError, ValueError):
    """An option value that cannot be rendered; the message names the option."""


@dataclass(frozen=True)
class PhantomOptions:
    """What to render. Sizes in pixels, lengths in cm, angles in degrees.

    seed: master seed (each sequence draws from ``(seed, index)``).
    sequences / frames: number of sequences and frames per sequence.
    size: image height = width (pixels).
    camera: ``"pinhole"`` or ``"double_sphere"``; ``fov_deg`` is the horizontal field of view
        across the image width (``None``: 90 for pinhole, 120 for double sphere, about 160 across the diagonal); ``xi``/``alpha``
        are the double-sphere parameters (ignored for pinhole).
    albedo_only: write the bare wall albedo (no lights, fall-off or specular): for photometric checks.
    step_cm: mean camera advance per frame. radius_cm: nominal colon radius.
    depth_cap_cm: depth beyond this is written as the cap (SimCol3D: 20 cm = code 65280).
    materials / lightings: texture and light-rig variants (1..3 each) cycled over the sequences,
        materials fastest: with the defaults, 9 sequences cover all 3 x 3 combinations once.
    principal_offset: ``(dx, dy)``, the principal point's shift from the image centre as fractions of
        the image size (``cx = (W-1)/2 + dx * W``), at most 0.25 each; the focal length stays the
        one ``fov_deg`` gives a centred camera, so the field of view grows on one side and shrinks
        on the other. ``(0, 0)`` (the default) is left out of :meth:`to_dict`, so the options hash
        (the cache folder) of every centred configuration is what it was before this option existed.
    """

    seed: int = 0
    sequences: int = 9
    frames: int = 60
    size: int = 256
    camera: str = "pinhole"
    fov_deg: Optional[float] = None
    xi: float = 0.4
    alpha: float = 0.55
    albedo_only: bool = False
    step_cm: float = 0.2
    radius_cm: float = 2.5
    depth_cap_cm: float = 20.0
    materials: tuple[int, ...] = (1, 2, 3)
    lightings: tuple[int, ...] = (1, 2, 3)
    principal_offset: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self):
        # tuples even when built from JSON/YAML lists, so options stay hashable and comparable
        object.__setattr__(self, "materials", tuple(int(m) for m in self.materials))
        object.__setattr__(self, "lightings", tuple(int(v) for v in self.lightings))
        offset = tuple(self.principal_offset)
        if len(offset) != 2 or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in offset):
            raise PhantomOptionsError(f"phantom option principal_offset={self.principal_offset!r}: expected two "
                                      "numbers (dx, dy)")
        object.__setattr__(self, "principal_offset", (float(offset[0]), float(offset[1])))
        validate(self)

    @property
    def fov(self) -> float:
        return float(self.fov_deg if self.fov_deg is not None else DEFAULT_FOV[self.camera])

    def to_dict(self) -> dict:
        d = asdict(self)
        d["materials"] = list(self.materials)
        d["lightings"] = list(self.lightings)
        if self.principal_offset == (0.0, 0.0):
            del d["principal_offset"]  # centred: the same dict, hash and manifest as before the option
        else:
            d["principal_offset"] = list(self.principal_offset)
        return d

    @classmethod
    def from_dict(cls, data: dict) -> "PhantomOptions":
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise PhantomOptionsError(f"phantom options: unknown keys {unknown} (known: {sorted(known)})")
        return cls(**data)

    def variant(self, index: int) -> tuple[int, int]:
        """(material, lighting) numbers of sequence ``index`` (0-based)."""
        combos = [(m, li) for li in self.lightings for m in self.materials]
        return combos[index % len(combos)]


def validate(o: PhantomOptions) -> None:
    def bad(key, value, want):
        raise PhantomOptionsError(f"phantom option {key}={value!r}: expected {want}")

    for key in ("seed", "sequences", "frames", "size"):
        v = getattr(o, key)
        if not isinstance(v, int) or isinstance(v, bool):
            bad(key, v, "an integer")
    if o.sequences < 1:
        bad("sequences", o.sequences, "at least 1")
    if o.frames < 2:
        bad("frames", o.frames, "at least 2 (pairs need neighbours)")
    if o.frames > 9999:
        bad("frames", o.frames, "at most 9999 (4-digit frame numbers)")
    if not 8 <= o.size <= 4096:
        bad("size", o.size, "between 8 and 4096 pixels")
    if o.camera not in CAMERAS:
        bad("camera", o.camera, f"one of {CAMERAS}")
    fov = o.fov_deg if o.fov_deg is not None else DEFAULT_FOV.get(o.camera, 90.0)
    limit = 150.0 if o.camera == "pinhole" else 179.0
    if not 10.0 <= fov <= limit:
        bad("fov_deg", o.fov_deg, f"between 10 and {limit:g} degrees for a {o.camera} camera")
    if o.camera == "double_sphere":
        if not -1.0 < o.xi < 1.0:
            bad("xi", o.xi, "in (-1, 1)")
        if not 0.0 <= o.alpha < 1.0:
            bad("alpha", o.alpha, "in [0, 1)")
    if not 0.01 <= o.step_cm <= 2.0:
        bad("step_cm", o.step_cm, "between 0.01 and 2 cm per frame")
    if not 1.0 <= o.radius_cm <= 5.0:
        bad("radius_cm", o.radius_cm, "between 1 and 5 cm")
    if not 1.0 <= o.depth_cap_cm <= 100.0:
        bad("depth_cap_cm", o.depth_cap_cm, "between 1 and 100 cm")
    if not all(math.isfinite(v) and abs(v) <= 0.25 for v in o.principal_offset):
        bad("principal_offset", list(o.principal_offset), "two fractions of the image size, each in [-0.25, 0.25]")
    for key in ("materials", "lightings"):
        v = getattr(o, key)
        if not v or any(m not in (1, 2, 3) for m in v) or len(set(v)) != len(v):
            bad(key, list(v), "distinct numbers from 1, 2, 3")


def options_hash(o: PhantomOptions, length: int = 16) -> str:
    """Content hash of the options and the renderer version (the cache folder name)."""
    blob = json.dumps({"options": o.to_dict(), "render_version": RENDER_VERSION}, sort_keys=True,
                      separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()[:length]


def sequence_name(index: int) -> str:
    """SimCol3D-style token of sequence ``index`` (0-based): ``S1``, ``S2``, ... (``Frames_S1``)."""
    return f"S{index + 1}"


def splits(names: list[str]) -> dict[str, list[str]]:
    """Hold out the last sequence as test and the one before as val (>= 3 sequences); with fewer,
    every split holds all sequences (a smoke-test set: train, val and test then share frames)."""
    if len(names) >= 3:
        return {"train": list(names[:-2]), "val": [names[-2]], "test": [names[-1]]}
    return {"train": list(names), "val": list(names), "test": list(names)}


def camera_vector(o: PhantomOptions) -> list[float]:
    """``[fx, fy, cx, cy, xi, alpha]`` for ``o.size`` x ``o.size`` pixels (pixel centres at integers).

    The focal length puts the ray at ``fov / 2`` from the axis on the image's left and right edges
    (``u = -0.5`` and ``u = W - 0.5``) of a centred camera; the principal point is the image centre
    ``(W - 1) / 2`` shifted by ``principal_offset`` times the image size.
    """
    half = o.size / 2
    theta = math.radians(o.fov) / 2
    if o.camera == "pinhole":
        f = half / math.tan(theta)
        xi = alpha = 0.0
    else:
        xi, alpha = float(o.xi), float(o.alpha)
        # double-sphere projection of the unit direction (sin theta, 0, cos theta)
        x, z = math.sin(theta), math.cos(theta)
        k = xi * 1.0 + z
        d2 = math.sqrt(x * x + k * k)
        den = alpha * d2 + (1 - alpha) * k
        if den <= 0:
            raise PhantomOptionsError(f"phantom option fov_deg={o.fov:g}: outside the double-sphere "
                                      f"camera's domain for xi={xi}, alpha={alpha}")
        f = half * den / x
    c = (o.size - 1) / 2
    dx, dy = o.principal_offset
    return [f, f, c + dx * o.size, c + dy * o.size, xi, alpha]


def options_from_config(phantom_cfg) -> PhantomOptions:
    """:class:`PhantomOptions` from a ``softennet.config.PhantomConfig`` (or a dict of its fields)."""
    get = phantom_cfg.get if isinstance(phantom_cfg, dict) else lambda k, d=None: getattr(phantom_cfg, k, d)
    return PhantomOptions(seed=int(get("seed", 0)), sequences=int(get("sequences", 9)), frames=int(get("frames", 60)),
                          size=int(get("size", 256)), camera=str(get("camera", "pinhole")),
                          fov_deg=get("fov_deg", None), xi=float(get("xi", 0.4)), alpha=float(get("ds_alpha", 0.55)),
                          principal_offset=tuple(get("principal_offset", (0.0, 0.0))))
