"""Centrelines, radius profiles and rotations that place the phantom's shapes (mm, radians)."""
from __future__ import annotations

import numpy as np


def bezier_curve(control: np.ndarray, n: int = 200) -> np.ndarray:
    """Bezier curve of (m, 3) control points by de Casteljau's scheme, n samples (n, 3)."""
    t = np.linspace(0.0, 1.0, n)[:, None, None]
    pts = np.broadcast_to(np.asarray(control, dtype=np.float64), (n,) + np.shape(control))
    while pts.shape[1] > 1:
        pts = (1 - t) * pts[:, :-1] + t * pts[:, 1:]
    return pts[:, 0]


def resample_polyline(points: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points at (nearly) equal arc-length spacing <= step along a dense polyline, and their
    arc length s (mm) from the first point."""
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(seg)]
    n = max(int(np.ceil(s[-1] / step)), 1) + 1
    s_new = np.linspace(0.0, s[-1], n)
    out = np.stack([np.interp(s_new, s, points[:, d]) for d in range(3)], axis=1)
    return out, s_new


def cosine_ramp(s: np.ndarray, s0: float, s1: float, r0: float, r1: float) -> np.ndarray:
    """r0 before s0, r1 after s1, a half-cosine blend in between."""
    t = np.clip((s - s0) / max(s1 - s0, 1e-9), 0.0, 1.0)
    return r0 + (r1 - r0) * 0.5 * (1.0 - np.cos(np.pi * t))


def unit(v: np.ndarray) -> np.ndarray:
    """`v` (3,) scaled to length 1, float64."""
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def rotation_about(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation matrix (3, 3) about an axis (any length) by angle (rad)."""
    a = unit(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A rotation about a uniformly random axis by an angle uniform in [0, max_deg]."""
    axis = rng.normal(size=3)
    return rotation_about(axis, np.deg2rad(rng.uniform(0.0, max_deg)))
