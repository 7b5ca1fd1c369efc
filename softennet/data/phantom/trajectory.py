"""Camera path through a procedural colon: along the centreline, off-centre, with small rotations.

Frame ``k`` sits at arc length ``s_k`` (advancing ``step`` cm per frame on average, +-30% smooth
variation), displaced from the centreline in its normal plane by a smooth offset of at most
``offset`` times the local minimum wall radius, and looks down the local tangent with smooth yaw,
pitch (a few degrees) and roll (tens of degrees) on top. Poses are right-handed camera-to-world
``[R | t]`` (cm) in the colon's world frame, camera axes x right, y down, z forward.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from softennet.data.phantom import colon as _c
from softennet.data.phantom.colon import smooth_noise


@dataclass
class Trajectory:
    s: np.ndarray   # (F,) arc length of each frame's centreline point (cm)
    R: np.ndarray   # (F, 3, 3) camera-to-world rotations
    t: np.ndarray   # (F, 3) camera centres (cm)

    def poses(self) -> np.ndarray:
        """(F, 4, 4) right-handed camera-to-world poses."""
        P = np.zeros((len(self.s), 4, 4))
        P[:, :3, :3] = self.R
        P[:, :3, 3] = self.t
        P[:, 3, 3] = 1
        return P


def _rot(axis: int, angle: np.ndarray) -> np.ndarray:
    """(F, 3, 3) rotations by ``angle`` (F,) radians about camera axis 0 (x), 1 (y) or 2 (z)."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros((len(angle), 3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    R[:, axis, axis] = 1
    R[:, i, i] = c
    R[:, j, j] = c
    R[:, i, j] = -s
    R[:, j, i] = s
    return R


def make_trajectory(rng: np.random.Generator, colon: "_c.Colon", frames: int, step: float, start: float = 3.0,
                    offset: float = 0.25, yaw_pitch_deg: float = 6.0, roll_deg: float = 20.0) -> Trajectory:
    """Draw a camera path of ``frames`` poses; see the module docstring."""
    if frames < 1 or step <= 0:
        raise ValueError(f"need frames >= 1 and step > 0, got frames={frames}, step={step}")
    k = np.arange(frames, dtype=np.float64)
    speed = step * (1 + 0.3 * smooth_noise(rng, k, (15.0, 60.0), 3))
    s = start + np.concatenate([[0.0], np.cumsum(speed[:-1])])
    if s[-1] > colon.length:
        raise ValueError(f"the path ({s[-1]:.1f} cm) runs past the colon's end ({colon.length:.1f} cm)")
    rows = colon.table[np.clip(np.rint(s / colon.ds).astype(int), 0, colon.table.shape[0] - 1)]
    # stay well inside: the offset is a fraction of the smallest radius within 1 cm of the camera
    rmin = colon.min_radius()
    win = int(round(1.0 / colon.ds))
    idx = np.rint(s / colon.ds).astype(int)
    local_min = np.array([rmin[max(0, i - win): i + win + 1].min() for i in idx])
    ox = offset * local_min * smooth_noise(rng, s, (6.0, 25.0), 3)
    oy = offset * local_min * smooth_noise(rng, s, (6.0, 25.0), 3)
    N, B, T = rows[:, _c.N], rows[:, _c.B], rows[:, _c.T]
    t = rows[:, _c.C] + ox[:, None] * N + oy[:, None] * B
    base = np.stack([N, B, T], axis=2)  # columns: camera x, y, z on the centreline frame
    yaw = np.radians(yaw_pitch_deg) * smooth_noise(rng, s, (5.0, 20.0), 3)
    pitch = np.radians(yaw_pitch_deg) * smooth_noise(rng, s, (5.0, 20.0), 3)
    roll = np.radians(roll_deg) * smooth_noise(rng, s, (10.0, 40.0), 3)
    R = base @ _rot(2, roll) @ _rot(1, yaw) @ _rot(0, pitch)
    return Trajectory(s=s, R=R, t=t)
