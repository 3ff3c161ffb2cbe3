"""Signed-distance shapes of the phantom (SDF, mm, negative inside) and their rendering on grids.

`Ellipsoid`, `Tube` (a chain of round cones along a sampled centreline: the exact distance to a
sphere swept along the curve with a varying radius, closed by rounded ends), `SmoothUnion` and
`SmoothSubtract` (polynomial smooth-min / smooth-max with a blend width k in mm).
`render(shape, grid, far)` evaluates a shape on a regular axis-aligned grid, each primitive only
in the index box of its bounding box widened by `far` + k, so the cost scales with the
primitives' size, not with the grid's.  Primitives are exact (to the float32 level) wherever
|SDF| < far and clamped to [-far, far] elsewhere; a smooth union of clamped children can differ
from the unclamped one near blends, so callers that need a field independent of the image keep
`far` fixed.  Every operation is 1-Lipschitz, so the field stays a distance bound (what the
partial-volume band relies on).
"""
from __future__ import annotations

import abc
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """Regular axis-aligned grid: node (i, j, k) sits at origin + (i, j, k) * spacing (mm)."""

    origin: np.ndarray
    spacing: np.ndarray
    shape: tuple[int, int, int]

    @staticmethod
    def covering(lo: np.ndarray, hi: np.ndarray, spacing: float | np.ndarray) -> "Grid":
        """The grid of `spacing` mm whose nodes cover the box [lo, hi] (mm)."""
        spacing = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (3,)).copy()
        n = np.ceil((np.asarray(hi) - np.asarray(lo)) / spacing).astype(int) + 1
        return Grid(np.asarray(lo, dtype=np.float64), spacing, (int(n[0]), int(n[1]), int(n[2])))

    def index_box(self, lo: np.ndarray, hi: np.ndarray) -> tuple[slice, slice, slice] | None:
        """Index slices of the nodes inside the world box [lo, hi]; None if empty."""
        i0 = np.maximum(np.ceil((lo - self.origin) / self.spacing), 0).astype(int)
        i1 = np.minimum(np.floor((hi - self.origin) / self.spacing) + 1, self.shape).astype(int)
        if np.any(i1 <= i0):
            return None
        return tuple(slice(int(a), int(b)) for a, b in zip(i0, i1))  # type: ignore[return-value]

    def axes(self, box: tuple[slice, slice, slice]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Broadcastable float32 node coordinates (n,1,1), (1,m,1), (1,1,l) of an index box."""
        out = []
        for d, s in enumerate(box):
            c = (self.origin[d] + np.arange(s.start, s.stop) * self.spacing[d]).astype(np.float32)
            shape = [1, 1, 1]
            shape[d] = len(c)
            out.append(c.reshape(shape))
        return out[0], out[1], out[2]

    def upper(self) -> np.ndarray:
        return self.origin + (np.asarray(self.shape) - 1) * self.spacing


def _sub_box(outer: tuple[slice, ...], inner: tuple[slice, ...]) -> tuple[slice, ...]:
    """`inner` (absolute indices, contained in `outer`) relative to `outer`."""
    return tuple(slice(i.start - o.start, i.stop - o.start) for o, i in zip(outer, inner))


def _intersect(a: tuple[slice, ...], b: tuple[slice, ...] | None) -> tuple[slice, ...] | None:
    if b is None:
        return None
    out = tuple(slice(max(x.start, y.start), min(x.stop, y.stop)) for x, y in zip(a, b))
    return None if any(s.stop <= s.start for s in out) else out


def smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum (blend width k mm; k = 0 gives min). 1-Lipschitz if a, b are."""
    if k <= 0:
        return np.minimum(a, b)
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * (k * 0.25)


def smax(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth maximum (blend width k mm): -smin(-a, -b, k)."""
    return -smin(-a, -b, k)


def _blend_in(out: np.ndarray, grid: Grid, box: tuple[slice, ...], far: float, shapes: tuple[Shape, ...],
              blends: tuple[float, ...], combine: Callable[[np.ndarray, np.ndarray, float], np.ndarray]
              ) -> np.ndarray:
    """`out` (the SDF on `box`) with each shape folded in by combine(out, shape SDF, k), one
    blend width k (mm) per shape; clamped to [-far, far]."""
    for shape, k in zip(shapes, blends):
        lo, hi = shape.bbox()
        # Outside this widened box the shape is farther than far + k: the blend leaves out unchanged.
        sub = _intersect(box, grid.index_box(lo - far - k, hi + far + k))
        if sub is None:
            continue
        rel = _sub_box(box, sub)
        out[rel] = combine(out[rel], shape.eval_box(grid, sub, far + k), k)
    return np.clip(out, -far, far)


class Shape(abc.ABC):
    """A solid given by its SDF; subclasses evaluate it on an index box of a grid."""

    @abc.abstractmethod
    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower (3,), upper (3,)) corners in mm of a box holding the solid."""

    @abc.abstractmethod
    def eval_box(self, grid: Grid, box: tuple[slice, ...], far: float) -> np.ndarray:
        """SDF on the nodes of `box`, float32, clamped to [-far, far]."""

    @abc.abstractmethod
    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "Shape":
        """The same solid moved by x -> rotation @ x + translation (rotation orthogonal)."""


@dataclass(frozen=True)
class Ellipsoid(Shape):
    """Ellipsoid: centre (3,) mm, axes (3, 3) orthonormal rows, radii (3,) mm.

    SDF: the first-order estimate k0 (k0 - 1) / k1 with k0 = |q / r|, k1 = |q / r^2| in the
    principal frame: exact on the surface (and everywhere for a sphere), unit gradient there.
    """

    center: np.ndarray
    axes: np.ndarray
    radii: np.ndarray

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        half = np.sqrt(((self.axes * self.radii[:, None]) ** 2).sum(axis=0))
        return self.center - half, self.center + half

    def eval_box(self, grid: Grid, box: tuple[slice, ...], far: float) -> np.ndarray:
        x, y, z = grid.axes(box)
        c = self.center.astype(np.float32)
        dx, dy, dz = x - c[0], y - c[1], z - c[2]
        k0 = np.zeros(np.broadcast_shapes(dx.shape, dy.shape, dz.shape), dtype=np.float32)
        k1 = np.zeros_like(k0)
        for j in range(3):
            a = self.axes[j].astype(np.float32)
            q = dx * a[0] + dy * a[1] + dz * a[2]
            r = np.float32(self.radii[j])
            k0 += (q / r) ** 2
            k1 += (q / (r * r)) ** 2
        k0 = np.sqrt(k0)
        k1 = np.sqrt(k1)
        d = np.where(k1 > 1e-12, k0 * (k0 - 1.0) / np.maximum(k1, 1e-12), -float(self.radii.min()))
        return np.clip(d, -far, far).astype(np.float32, copy=False)

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "Ellipsoid":
        return Ellipsoid(rotation @ self.center + translation, self.axes @ rotation.T, self.radii)

    def volume_mm3(self) -> float:
        return float(4.0 / 3.0 * np.pi * np.prod(self.radii))


def sphere(center: np.ndarray, radius: float) -> Ellipsoid:
    return Ellipsoid(np.asarray(center, dtype=np.float64), np.eye(3), np.full(3, float(radius)))


def _round_cone(x, y, z, a: np.ndarray, b: np.ndarray, r1: float, r2: float) -> np.ndarray:
    """Exact SDF of the convex hull of the spheres (a, r1) and (b, r2), |r1 - r2| < |b - a|.

    In the half-plane (axial t, radial rho) the hull's side is the common tangent of the two
    circles, with outward normal (s, c), s = (r1 - r2) / L; the normals through the tangent
    points pass through the centres, so tau = t c - rho s selects sphere 1 (tau < 0), sphere 2
    (tau > L c) or the cone side.
    """
    ba = (b - a).astype(np.float64)
    length = float(np.linalg.norm(ba))
    e = (ba / length).astype(np.float32)
    a = a.astype(np.float32)
    px, py, pz = x - a[0], y - a[1], z - a[2]
    t = px * e[0] + py * e[1] + pz * e[2]
    rho = np.sqrt(np.maximum(px * px + py * py + pz * pz - t * t, 0.0))
    s = (r1 - r2) / length
    c = np.sqrt(1.0 - s * s)
    tau = t * c - rho * s
    side = t * s + rho * c - r1
    cap1 = np.sqrt(t * t + rho * rho) - r1
    cap2 = np.sqrt((t - length) ** 2 + rho * rho) - r2
    return np.where(tau < 0, cap1, np.where(tau > length * c, cap2, side))


@dataclass(frozen=True)
class Tube(Shape):
    """Sphere swept along a sampled centreline: points (K, 3) mm, radii (K,) mm; both ends
    are rounded (closed) by the end spheres."""

    points: np.ndarray
    radii: np.ndarray

    def __post_init__(self) -> None:
        seg = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        if np.any(np.abs(np.diff(self.radii)) >= seg):
            raise ValueError("tube radius changes faster than its centreline advances")

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        r = self.radii[:, None]
        return (self.points - r).min(axis=0), (self.points + r).max(axis=0)

    def eval_box(self, grid: Grid, box: tuple[slice, ...], far: float) -> np.ndarray:
        out = np.full(tuple(s.stop - s.start for s in box), far, dtype=np.float32)
        p, r = self.points, self.radii
        for i in range(len(p) - 1):
            lo = np.minimum(p[i] - r[i], p[i + 1] - r[i + 1]) - far
            hi = np.maximum(p[i] + r[i], p[i + 1] + r[i + 1]) + far
            sub = _intersect(box, grid.index_box(lo, hi))
            if sub is None:
                continue
            x, y, z = grid.axes(sub)
            rel = _sub_box(box, sub)
            np.minimum(out[rel], _round_cone(x, y, z, p[i], p[i + 1], float(r[i]), float(r[i + 1])),
                       out=out[rel])
        return np.maximum(out, -far)

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "Tube":
        return Tube(self.points @ rotation.T + translation, self.radii)


@dataclass(frozen=True)
class SmoothUnion(Shape):
    """Children joined one after another by smooth-min with their own blend width k (mm)."""

    children: tuple[Shape, ...]
    blends: tuple[float, ...]

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        boxes = [c.bbox() for c in self.children]
        return np.min([b[0] for b in boxes], axis=0), np.max([b[1] for b in boxes], axis=0)

    def eval_box(self, grid: Grid, box: tuple[slice, ...], far: float) -> np.ndarray:
        # Start above far + k so that the empty start does not blend with the first child.
        out = np.full(tuple(s.stop - s.start for s in box), far + max(self.blends) + 1.0, dtype=np.float32)
        return _blend_in(out, grid, box, far, self.children, self.blends, smin)

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "SmoothUnion":
        return SmoothUnion(tuple(c.transformed(rotation, translation) for c in self.children), self.blends)


@dataclass(frozen=True)
class SmoothSubtract(Shape):
    """`base` with each cutter removed by smooth-max(base, -cutter) of blend width k (mm)."""

    base: Shape
    cutters: tuple[Shape, ...]
    blends: tuple[float, ...]

    def bbox(self) -> tuple[np.ndarray, np.ndarray]:
        return self.base.bbox()

    def eval_box(self, grid: Grid, box: tuple[slice, ...], far: float) -> np.ndarray:
        out = self.base.eval_box(grid, box, far)
        return _blend_in(out, grid, box, far, self.cutters, self.blends, lambda a, c, k: smax(a, -c, k))

    def transformed(self, rotation: np.ndarray, translation: np.ndarray) -> "SmoothSubtract":
        return SmoothSubtract(self.base.transformed(rotation, translation),
                              tuple(c.transformed(rotation, translation) for c in self.cutters), self.blends)


def render(shape: Shape, grid: Grid, far: float) -> np.ndarray:
    """SDF of `shape` on every node of `grid`, float32 (nx, ny, nz), clamped to [-far, far]."""
    out = np.full(grid.shape, far, dtype=np.float32)
    lo, hi = shape.bbox()
    box = grid.index_box(lo - far, hi + far)
    if box is not None:
        out[box] = shape.eval_box(grid, box, far)
    return out


def ellipsoid_exit_distance(radii: np.ndarray, axes: np.ndarray, direction: np.ndarray) -> float:
    """Distance (mm) from an ellipsoid's centre to its surface along a unit direction (3,);
    radii (3,) mm along the rows of axes (3, 3)."""
    q = axes @ direction
    return float(1.0 / np.sqrt(np.sum((q / radii) ** 2)))
