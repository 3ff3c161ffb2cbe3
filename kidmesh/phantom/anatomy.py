"""Anatomy of the synthetic MRU phantom as signed-distance fields (SDF, mm, negative inside).

Two layers:

* Shapes: `Ellipsoid`, `Tube` (a chain of round cones along a sampled centreline: the exact
  distance to a sphere swept along the curve with a varying radius, closed by rounded ends),
  `SmoothUnion` and `SmoothSubtract` (polynomial smooth-min / smooth-max with a blend width k
  in mm).  `render(shape, grid, far)` evaluates a shape on a regular axis-aligned grid, each
  primitive only in the index box of its bounding box widened by `far` + k, so the cost scales
  with the primitives' size, not with the grid's.  Primitives are exact (to the float32 level)
  wherever |SDF| < far and clamped to [-far, far] elsewhere; a smooth union of clamped children
  can differ from the unclamped one near blends, so callers that need a field independent of
  the image keep `far` fixed.  Every operation is 1-Lipschitz, so the field stays a distance
  bound (what the partial-volume band relies on).
* `draw_anatomy(seed, index, attempt)`: one patient's kidney in the body frame (RAS axes, mm):
  the collecting system (dilated renal pelvis, 2-4 major calyces branching into minor calyces
  with cupped / blunted / clubbed ends by SFU grade, a narrowed UPJ, a curved proximal ureter
  with a rounded end) for the pre-operative and the post-pyeloplasty stage, the kidney
  parenchyma, and bright distractors (spinal canal, bowel loops, an optional renal cyst).

Kidney-local frame used while drawing: u medial (towards the hilum), v anterior, w superior.
"""
from __future__ import annotations

import abc
import os
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

GRADES = (1, 2, 3, 4)
# SFU grade -> ranges (low, high).  Pediatric scale; APD = anteroposterior pelvic diameter.
APD_MM = {1: (8.0, 12.0), 2: (12.0, 18.0), 3: (18.0, 26.0), 4: (26.0, 35.0)}
INFUNDIBULUM_RADIUS_MM = {1: (1.0, 1.6), 2: (1.5, 2.3), 3: (2.2, 3.1), 4: (2.9, 4.0)}
PARENCHYMA_MM = {1: (8.0, 11.0), 2: (6.5, 9.0), 3: (5.0, 7.0), 4: (3.0, 5.0)}   # at 70 mm kidney
CALYX_END = {1: "cupped", 2: "cupped", 3: "blunted", 4: "clubbed"}
CUP_DEPTH = {1: 0.45, 2: 0.3}          # papilla indentation, fraction of the cup radius
KIDNEY_LENGTH_MM = (50.0, 90.0)
UPJ_PRE_DIAMETER_MM = (1.0, 3.0)
UPJ_POST_DIAMETER_MM = (4.0, 6.0)
URETER_DIAMETER_MM = (2.0, 4.0)
URETER_LENGTH_MM = (24.0, 34.0)        # centreline length beyond the UPJ neck
APD_REDUCTION = (0.3, 0.6)             # post-pyeloplasty APD reduction
MAX_SLOPE = 0.6                        # |dr/ds| along tubes: keeps round-cone chains well formed
STEP_MM = 1.2                          # centreline sampling step of tubes (chord error < 0.02 mm)


# ------------------------------------------------------------------------------------------
# Grids and shapes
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
    return -smin(-a, -b, k)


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
        for child, k in zip(self.children, self.blends):
            lo, hi = child.bbox()
            # Outside this widened box the child is farther than far + k: smin leaves out unchanged.
            sub = _intersect(box, grid.index_box(lo - far - k, hi + far + k))
            if sub is None:
                continue
            rel = _sub_box(box, sub)
            out[rel] = smin(out[rel], child.eval_box(grid, sub, far + k), k)
        return np.clip(out, -far, far)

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
        for cutter, k in zip(self.cutters, self.blends):
            lo, hi = cutter.bbox()
            sub = _intersect(box, grid.index_box(lo - far - k, hi + far + k))
            if sub is None:
                continue
            rel = _sub_box(box, sub)
            out[rel] = smax(out[rel], -cutter.eval_box(grid, sub, far + k), k)
        return np.clip(out, -far, far)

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


# ------------------------------------------------------------------------------------------
# Curves
def _de_casteljau(control: np.ndarray, n: int = 200) -> np.ndarray:
    """Bezier curve through (m, 3) control points, n samples (n, 3)."""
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


def _cosine_ramp(s: np.ndarray, s0: float, s1: float, r0: float, r1: float) -> np.ndarray:
    """r0 before s0, r1 after s1, a half-cosine blend in between."""
    t = np.clip((s - s0) / max(s1 - s0, 1e-9), 0.0, 1.0)
    return r0 + (r1 - r0) * 0.5 * (1.0 - np.cos(np.pi * t))


def _unit(v: np.ndarray) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues rotation matrix (3, 3) about a unit axis by angle (rad)."""
    a = _unit(axis)
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * (k @ k)


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A rotation about a uniformly random axis by an angle uniform in [0, max_deg]."""
    axis = rng.normal(size=3)
    return _rotation(axis, np.deg2rad(rng.uniform(0.0, max_deg)))


def _ray_ellipsoid_exit(radii: np.ndarray, axes: np.ndarray, direction: np.ndarray) -> float:
    """Distance from an ellipsoid's centre to its surface along a unit direction."""
    q = axes @ direction
    return float(1.0 / np.sqrt(np.sum((q / radii) ** 2)))


# ------------------------------------------------------------------------------------------
# The patient
@dataclass(frozen=True)
class Calyx:
    """One minor calyx: where its end is and what it looks like (body frame, mm)."""

    major: int
    end_center: np.ndarray      # centre of the end sphere
    direction: np.ndarray       # unit, pointing out of the calyx end (towards the papilla)
    neck_radius_mm: float
    end_radius_mm: float
    end_shape: str              # cupped | blunted | clubbed


@dataclass(frozen=True)
class Stage:
    """One stage (pre | post) of the collecting system in the body frame (mm)."""

    name: str
    shape: Shape
    pelvis: Ellipsoid
    outlet: Tube
    upj_center: np.ndarray
    upj_radius_mm: float
    ureter_end_center: np.ndarray
    ureter_end_direction: np.ndarray
    ureter_radius_mm: float
    ureter_length_mm: float


@dataclass(frozen=True)
class Distractor:
    kind: str                   # spinal_canal | vertebral_body | bowel | cyst
    shape: Shape
    intensity: float            # T2 signal relative to urine (1.0)
    wall_mm: float = 0.0        # bowel: a darker wall of this thickness inside the surface
    wall_intensity: float = 0.0


@dataclass(frozen=True)
class Anatomy:
    """One synthetic patient in the body frame (RAS axes, mm); stages share everything but
    the pelvis and the UPJ."""

    index: int
    seed: int
    attempt: int
    grade: int
    side: str
    kidney_length_mm: float
    kidney: Shape
    parenchyma_mm: float
    stages: dict[str, Stage]
    calyces: tuple[Calyx, ...]
    n_major: int
    distractors: tuple[Distractor, ...] = field(default_factory=tuple)
    parameters: dict[str, Any] = field(default_factory=dict)


def anatomy_rng(seed: int, index: int, attempt: int) -> np.random.Generator:
    """The anatomy stream of patient `index`: depends only on (seed, index, attempt)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), int(index), 1, int(attempt)]))


def _local_to_body(side: str, rng: np.random.Generator) -> np.ndarray:
    """Orthogonal (3, 3) map from kidney-local (u medial, v anterior, w superior) to body RAS:
    the upper pole tilted medially and posteriorly, the hilum turned anteriorly."""
    s = 1.0 if side == "left" else -1.0    # RAS +x is the patient's right: a left kidney's medial is +x
    mirror = np.diag([s, 1.0, 1.0])
    tilt_ml = np.deg2rad(rng.uniform(5.0, 18.0))      # upper pole towards the midline
    tilt_ap = np.deg2rad(rng.uniform(5.0, 18.0))      # upper pole posterior
    hilum = np.deg2rad(rng.uniform(15.0, 35.0))       # hilum faces antero-medially
    rz = _rotation(np.array([0, 0, 1.0]), s * hilum)
    rx = _rotation(np.array([1.0, 0, 0]), tilt_ap)
    ry = _rotation(np.array([0, 1.0, 0]), s * tilt_ml)
    return rz @ rx @ ry @ mirror


def draw_anatomy(seed: int, index: int, attempt: int = 0, grade: int | None = None,
                 templates: dict[str, "Template"] | None = None) -> Anatomy:
    """Draw patient `index` of cohort `seed` (resample number `attempt`); `grade` fixes the SFU
    grade (1-4), otherwise it is drawn uniformly.  Pure parameters: no grids are evaluated.

    templates: {"left": Template, "right": Template} (see `load_hubmap_template`): the calyx
    layout, pelvis orientation and proximal ureter path come from the reference collecting
    system of the drawn side, scaled to the drawn kidney length and jittered; sizes (pelvis
    APD, calyx and UPJ widths, ureter) still follow the grade."""
    rng = anatomy_rng(seed, index, attempt)
    g = int(rng.integers(1, 5)) if grade is None else int(grade)
    if g not in GRADES:
        raise ValueError(f"SFU grade must be 1-4, got {grade}")
    side = "left" if rng.random() < 0.5 else "right"
    template = None if templates is None else templates[side]
    if template is None:
        to_body = _local_to_body(side, rng)
    else:     # the reference already carries the kidney's natural tilt; add a small jitter
        to_body = random_rotation(rng, 8.0) @ np.diag([1.0 if side == "left" else -1.0, 1.0, 1.0])

    # Kidney (local frame, centred at the origin); hydronephrosis enlarges it a little.
    length = rng.uniform(*KIDNEY_LENGTH_MM)
    scale = length / 70.0
    grow = 1.0 + 0.05 * (g - 1)
    semi_k = np.array([length * rng.uniform(0.22, 0.26) * grow,   # u: half width
                       length * rng.uniform(0.18, 0.21) * grow,   # v: half thickness
                       length / 2.0])                             # w: half length
    t_par = rng.uniform(*PARENCHYMA_MM[g]) * scale
    apd = rng.uniform(*APD_MM[g])
    semi_v = apd / 2.0
    if template is not None:
        # Scale the reference so that its kidney (tips plus parenchyma) has the drawn length.
        t_scale = (length / 2.0 - t_par) / float(template.kidney_semi_axes(0.0)[2])
        tpl = template.scaled(t_scale, rng)
        semi_k = tpl.kidney_semi_axes(t_par)
    inner = semi_k - t_par

    # Pelvis.
    if template is None:
        semi_p = np.array([semi_v * rng.uniform(0.9, 1.25), semi_v,
                           min(semi_v * rng.uniform(1.1, 1.45), 0.42 * length)])
        pelvis_axes = random_rotation(rng, 15.0).T          # rows: the pelvis principal axes (local)
        c_p = np.array([semi_k[0] * rng.uniform(0.45, 0.6) + 0.35 * semi_p[0],
                        rng.uniform(-0.12, 0.12) * semi_k[1],
                        rng.uniform(-0.12, 0.05) * semi_k[2]])
    else:
        # The reference pelvis's orientation and (bounded) shape, sized by the grade's APD; a
        # dilated pelvis balloons medially out of the hilum, so its centre moves medially by
        # most of what its medial reach gained over the reference's.
        pelvis_axes = tpl.pelvis_axes
        ratios = tpl.pelvis_semi / tpl.pelvis_semi[tpl.pelvis_ap_axis]
        semi_p = np.minimum(np.clip(ratios, 0.9, 1.35) * semi_v, 0.42 * length)
        medial = np.array([1.0, 0.0, 0.0])
        gain = (_ray_ellipsoid_exit(semi_p, pelvis_axes, medial)
                - _ray_ellipsoid_exit(tpl.pelvis_semi, pelvis_axes, medial))
        c_p = tpl.pelvis_center + 0.8 * max(gain, 0.0) * medial
    ap_axis = 1 if template is None else tpl.pelvis_ap_axis     # the pelvis axis that is the APD
    reduction = rng.uniform(*APD_REDUCTION)
    shrink = np.full(3, 1 - 0.5 * reduction)
    shrink[ap_axis] = 1 - reduction
    semi_post = semi_p * shrink

    # Major and minor calyces.
    n_major = int(rng.choice([2, 3, 4], p=[0.25, 0.5, 0.25]))
    r_inf = rng.uniform(*INFUNDIBULUM_RADIUS_MM[g]) * min(1.0, 0.6 + 0.4 * scale)
    end_shape = CALYX_END[g]
    sinus = np.array([0.15 * semi_k[0], 0.0, 0.5 * c_p[2]])
    thetas = np.linspace(25.0, 155.0, n_major) + rng.uniform(-8.0, 8.0, n_major)

    def direction(theta_deg: float, phi_deg: float) -> np.ndarray:
        th, ph = np.deg2rad(theta_deg), np.deg2rad(phi_deg)
        return _unit([-np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])

    def inner_hit(origin: np.ndarray, d: np.ndarray) -> np.ndarray:
        # Ray origin + t d against the inner kidney ellipsoid (origin inside it).
        a = np.sum((d / inner) ** 2)
        b = 2 * np.sum(origin * d / inner ** 2)
        c = np.sum((origin / inner) ** 2) - 1.0
        return origin + d * (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)

    if template is not None:
        n_major = len(tpl.branches)
    tubes_local: list[tuple[np.ndarray, np.ndarray, float]] = []   # (points, radii, blend)
    cutters_local: list[tuple[np.ndarray, float, float]] = []      # (centre, radius, blend)
    calyces: list[Calyx] = []
    for j in range(n_major):
        # Branch point of major calyx j, then the ends of its minor calyces (local mm).
        if template is None:
            theta = thetas[j]
            tip_major = inner_hit(sinus, direction(theta, rng.uniform(-10, 10)))
            branch = sinus + rng.uniform(0.45, 0.6) * (tip_major - sinus)
        else:
            branch = tpl.branches[j]
        towards = _unit(branch - c_p)
        start = c_p + 0.25 * _ray_ellipsoid_exit(semi_post, pelvis_axes, towards) * towards
        mid = 0.5 * (start + branch)
        bend = rng.normal(size=3)
        bend -= bend.dot(towards) * towards
        ctrl = mid + 0.12 * np.linalg.norm(branch - start) * _unit(bend)
        pts, s = resample_polyline(_de_casteljau(np.array([start, ctrl, branch])), STEP_MM)
        rad = _cosine_ramp(s, 0.0, s[-1], r_inf, 0.9 * r_inf)
        tubes_local.append((pts, rad, rng.uniform(1.5, 2.5)))
        if template is None:
            n_minor = int(rng.choice([2, 3], p=[0.5, 0.5])) if j in (0, n_major - 1) else 2
            phis = np.linspace(-30.0, 30.0, n_minor) + rng.uniform(-6.0, 6.0, n_minor)
            tips = (inner_hit(sinus, direction(theta + rng.uniform(-12.0, 12.0), phi)) for phi in phis)
        else:
            tips = iter(tpl.tips[j])
        for tip in tips:
            r_neck = 0.9 * r_inf * rng.uniform(0.75, 0.9)
            if end_shape == "cupped":
                r_end = r_neck * rng.uniform(1.3, 1.55)
            elif end_shape == "blunted":
                r_end = r_neck * rng.uniform(1.1, 1.25)
            else:
                r_end = r_neck * rng.uniform(1.45, 1.8)
            axis = _unit(tip - branch)
            end_c = tip - axis * r_end
            length_m = float(np.linalg.norm(end_c - branch))
            flare = max((r_end - r_neck) / MAX_SLOPE, 1.0)
            pts, s = resample_polyline(np.array([branch, end_c]), STEP_MM)
            rad = _cosine_ramp(s, 0.0, min(2.0, 0.3 * length_m), 0.9 * r_inf, r_neck)
            rad = np.where(s > length_m - flare, _cosine_ramp(s, length_m - flare, length_m, r_neck, r_end), rad)
            if length_m < flare + 1.0 or np.any(np.abs(np.diff(rad)) >= np.diff(s)):
                # Too short a minor calyx for its flare: draw it as a plain end sphere.
                pts, rad = np.array([branch, end_c]), np.array([0.9 * r_inf, r_end])
                if abs(rad[1] - rad[0]) >= np.linalg.norm(end_c - branch):
                    rad[1] = rad[0]
                    r_end = rad[0]
            tubes_local.append((pts, rad, 1.0))
            if end_shape == "cupped":
                rho = 0.75 * r_end
                depth = CUP_DEPTH[g] * r_end
                cutters_local.append((end_c + axis * (r_end + rho - depth), rho, 0.3))
            elif end_shape == "blunted":
                rho = 3.0 * r_end
                cutters_local.append((end_c + axis * (r_end + rho - 0.15 * r_end), rho, 0.5))
            calyces.append(Calyx(j, end_c, axis, float(r_neck), float(r_end), end_shape))

    # UPJ and ureter: one centreline for both stages, radius profiles differ.
    d_out = (_unit([rng.uniform(0.3, 0.7), rng.uniform(-0.25, 0.25), -1.0]) if template is None
             else _unit(tpl.upj - c_p))
    e_pre = _ray_ellipsoid_exit(semi_p, pelvis_axes, d_out)
    e_post = _ray_ellipsoid_exit(semi_post, pelvis_axes, d_out)
    d_ureter = rng.uniform(*URETER_DIAMETER_MM)
    r_ur = d_ureter / 2.0
    r_upj_pre = rng.uniform(UPJ_PRE_DIAMETER_MM[0], min(UPJ_PRE_DIAMETER_MM[1], 0.85 * d_ureter)) / 2.0
    r_upj_post = rng.uniform(*UPJ_POST_DIAMETER_MM) / 2.0
    neck = rng.uniform(3.0, 6.0)
    l_ur = rng.uniform(*URETER_LENGTH_MM)
    s_start = 0.2 * e_post
    s_neck0 = e_pre + 2.5
    s_neck1 = s_neck0 + neck
    p0 = c_p + s_start * d_out
    q1 = c_p + (s_neck1 + 2.0) * d_out
    if template is None:
        down = _unit([rng.uniform(0.05, 0.25), rng.uniform(-0.2, 0.1), -1.0])
        ureter_curve = _de_casteljau(np.array([q1, q1 + 0.4 * l_ur * d_out,
                                               q1 + 0.4 * l_ur * d_out + 0.65 * l_ur * down]))
    else:     # the reference ureter below its UPJ, moved to the end of the neck, cut at l_ur
        path = tpl.ureter - tpl.ureter[0] + q1
        pts, s_path = resample_polyline(path, 0.25)
        ureter_curve = pts[s_path <= l_ur * 1.05]
    centre = np.vstack([np.linspace(p0, q1, 50)[:-1], ureter_curve])
    pts_out, s_out = resample_polyline(centre, STEP_MM)
    s_abs = s_out + s_start                      # arc length measured from the pelvis centre
    ureter_len = float(s_abs[-1] - s_neck1)
    wobble = 1.0 + 0.05 * np.sin(2 * np.pi * s_abs / rng.uniform(8.0, 14.0) + rng.uniform(0, 2 * np.pi))

    def outlet_radii(e_pelvis: float, semi: np.ndarray, r_upj: float) -> np.ndarray:
        r_funnel = max(0.6 * float(semi.min()), r_upj)
        ramp_start = min(0.8 * e_pelvis, s_neck0 - (r_funnel - r_upj) / MAX_SLOPE * 1.6)
        ramp_start = max(ramp_start, s_start)
        r_funnel = min(r_funnel, r_upj + MAX_SLOPE / 1.6 * (s_neck0 - ramp_start))
        r = _cosine_ramp(s_abs, ramp_start, s_neck0, r_funnel, r_upj)
        r = np.where(s_abs > s_neck1, _cosine_ramp(s_abs, s_neck1, s_neck1 + 4.0, r_upj, r_ur) , r)
        return np.where(s_abs > s_neck1 + 4.0, r_ur * wobble, r)

    ureter_dir = _unit(pts_out[-1] - pts_out[-2])
    k_out = 1.5
    stages: dict[str, Stage] = {}
    pelvis_semis = {"pre": semi_p, "post": semi_post}
    exits = {"pre": e_pre, "post": e_post}
    upj_r = {"pre": r_upj_pre, "post": r_upj_post}
    mid_neck = 0.5 * (s_neck0 + s_neck1)
    upj_c_local = c_p + mid_neck * d_out

    def body_point(p: np.ndarray) -> np.ndarray:
        return np.asarray(p) @ to_body.T

    body_tubes = [Tube(body_point(pts), rad) for pts, rad, _ in tubes_local]
    body_blends = [k for _, _, k in tubes_local]
    body_cutters = [sphere(body_point(c), r) for c, r, _ in cutters_local]
    cutter_blends = tuple(k for _, _, k in cutters_local)
    for name in ("pre", "post"):
        pelvis = Ellipsoid(body_point(c_p), pelvis_axes @ to_body.T, pelvis_semis[name])
        outlet = Tube(body_point(pts_out), outlet_radii(exits[name], pelvis_semis[name], upj_r[name]))
        union = SmoothUnion(tuple([pelvis, outlet] + body_tubes), tuple([0.0, k_out] + body_blends))
        shape: Shape = SmoothSubtract(union, tuple(body_cutters), cutter_blends) if body_cutters else union
        stages[name] = Stage(name, shape, pelvis, outlet, body_point(upj_c_local), float(upj_r[name]),
                             body_point(pts_out[-1]), ureter_dir @ to_body.T, float(r_ur), ureter_len)

    # Kidney parenchyma: an ellipsoid with a smooth hilar notch on the medial side.
    local_axes = np.eye(3) if template is None else tpl.kidney_axes
    kidney_axes = local_axes @ to_body.T        # rows: the kidney's axes in the body frame
    bean = Ellipsoid(np.zeros(3), kidney_axes, semi_k)
    notch = sphere(body_point(np.array([semi_k[0] * 1.25, c_p[1], c_p[2]])), 0.55 * semi_k[0])
    kidney = SmoothSubtract(bean, (notch,), (4.0,))

    body_calyces = tuple(replace(c, end_center=body_point(c.end_center), direction=c.direction @ to_body.T)
                         for c in calyces)
    anatomy = Anatomy(index=index, seed=seed, attempt=attempt, grade=g, side=side,
                      kidney_length_mm=float(length), kidney=kidney, parenchyma_mm=float(t_par),
                      stages=stages, calyces=body_calyces, n_major=n_major,
                      parameters={"kidney_semi_axes_mm": semi_k.tolist(), "pelvis_apd_reduction": reduction,
                                  "pelvis_ap_axis": ap_axis,
                                  "upj_neck_length_mm": neck,
                                  "family": "synthetic" if template is None else "hubmap",
                                  **({} if template is None else {"template": template.source,
                                                                  "template_scale": t_scale})})
    return replace(anatomy, distractors=_distractors(anatomy, rng))


def _distractors(anatomy: Anatomy, rng: np.random.Generator) -> tuple[Distractor, ...]:
    """Bright fluid structures a segmenter can confuse with urine, placed clear of the
    collecting system: spinal canal (CSF) with its vertebral bodies, bowel loops, a cyst."""
    lo, hi = anatomy.stages["pre"].shape.bbox()
    k_lo, k_hi = anatomy.kidney.bbox()
    s = 1.0 if anatomy.side == "left" else -1.0      # +1: the midline lies towards +x
    medial_edge = hi[0] if s > 0 else lo[0]
    out: list[Distractor] = []

    # Spine: vertebral bodies and the canal behind them, along the superior-inferior axis.
    r_vert = rng.uniform(10.0, 15.0)
    x_mid = medial_edge + s * (r_vert + rng.uniform(10.0, 20.0))
    y_vert = 0.5 * (lo[1] + hi[1]) - rng.uniform(0.0, 10.0)
    r_canal = rng.uniform(5.0, 7.5)
    y_canal = y_vert - r_vert - rng.uniform(4.0, 8.0) - r_canal
    z_lo, z_hi = lo[2] - 200.0, hi[2] + 200.0
    canal = Tube(np.array([[x_mid, y_canal, z_lo], [x_mid, y_canal, z_hi]]), np.array([r_canal, r_canal]))
    out.append(Distractor("spinal_canal", canal, rng.uniform(0.85, 1.0)))
    column = Tube(np.array([[x_mid, y_vert, z_lo], [x_mid, y_vert, z_hi]]), np.array([r_vert, r_vert]))
    out.append(Distractor("vertebral_body", column, rng.uniform(0.2, 0.3)))

    # Bowel loops: curved tubes in front of the kidney, fluid-filled with a darker wall.
    front = max(hi[1], k_hi[1])
    for _ in range(int(rng.integers(2, 5))):
        r_b = rng.uniform(5.0, 11.0)
        y0 = front + r_b + rng.uniform(4.0, 18.0)
        x0 = rng.uniform(k_lo[0] - 10.0, k_hi[0] + 10.0)
        z0 = rng.uniform(lo[2], hi[2])
        heading = rng.uniform(0, 2 * np.pi)
        length = rng.uniform(60.0, 140.0)
        t = np.linspace(-0.5, 0.5, 120)[:, None] * length
        along = np.array([np.cos(heading), 0.0, np.sin(heading)])
        across = np.array([-np.sin(heading), 0.0, np.cos(heading)])
        amp, wav, ph = rng.uniform(8.0, 20.0), rng.uniform(40.0, 90.0), rng.uniform(0, 2 * np.pi)
        lift = rng.uniform(0.0, 6.0)
        pts = (np.array([x0, y0, z0]) + t * along + amp * np.sin(2 * np.pi * t / wav + ph) * across
               + np.array([0.0, 1.0, 0.0]) * lift * (1 + np.cos(2 * np.pi * t / wav + ph)))
        pts, _ = resample_polyline(pts, 2.0)
        out.append(Distractor("bowel", Tube(pts, np.full(len(pts), r_b)), rng.uniform(0.55, 0.9),
                              wall_mm=rng.uniform(1.0, 2.0), wall_intensity=rng.uniform(0.2, 0.35)))

    # A simple renal cyst in a pole, only where it keeps clear of the collecting system.
    if rng.random() < 0.3:
        semi_k = np.asarray(anatomy.parameters["kidney_semi_axes_mm"])
        r_c = rng.uniform(3.0, 7.0)
        pole = 1.0 if rng.random() < 0.5 else -1.0
        local = np.array([-0.35 * semi_k[0], rng.uniform(-0.2, 0.2) * semi_k[1], pole * 0.7 * semi_k[2]])
        axes = anatomy.kidney.base.axes if isinstance(anatomy.kidney, SmoothSubtract) else np.eye(3)
        centre = local @ axes
        if _clear_of(anatomy, centre, r_c + 2.0):
            out.append(Distractor("cyst", sphere(centre, r_c), rng.uniform(0.9, 1.0)))
    return tuple(out)


def _clear_of(anatomy: Anatomy, point: np.ndarray, clearance: float) -> bool:
    """True if the pre-operative collecting system is farther than `clearance` mm from `point`."""
    far = clearance + 1.0
    grid = Grid(np.asarray(point, dtype=np.float64), np.ones(3), (1, 1, 1))
    value = render(anatomy.stages["pre"].shape, grid, far)[0, 0, 0]
    return bool(value > clearance)


# ------------------------------------------------------------------------------------------
# The true surface
def field_on_grid(shape: Shape, resolution_mm: float, far: float) -> tuple[Grid, np.ndarray]:
    """SDF of `shape` on a grid of `resolution_mm` covering its bounding box plus `far` + one
    node on every side (so the zero level set is closed inside the grid).  The nodes lie on
    the global lattice (multiples of the resolution), so the surface does not depend on `far`."""
    lo, hi = shape.bbox()
    pad = far + 2 * resolution_mm
    lo = np.floor((lo - pad) / resolution_mm) * resolution_mm
    grid = Grid.covering(lo, hi + pad, resolution_mm)
    return grid, render(shape, grid, far)


def surface_from_field(grid: Grid, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes of the zero level set: vertices (V, 3) float64 mm in the grid's frame,
    faces (F, 3) int64 wound so that right-hand normals point out of the solid (SDF < 0)."""
    from skimage.measure import marching_cubes

    # A node (almost) on the level set gives vertices that coincide with it, i.e. slivers
    # whose float32 coordinates can fold over each other; keep every node at least 1 um off
    # the level set, on its own side (so the topology is unchanged).
    tiny = np.float32(1e-3)
    v = np.where(np.abs(values) < tiny, np.where(values < 0, -tiny, tiny), values)
    verts, faces, _, _ = marching_cubes(v, level=0.0, spacing=tuple(grid.spacing), method="lewiner",
                                        allow_degenerate=False)
    verts = verts.astype(np.float64) + grid.origin
    faces = faces.astype(np.int64)
    if signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()
    return verts, faces


def signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Enclosed volume (mm^3) by the divergence theorem; positive for outward winding."""
    c = vertices.mean(axis=0)
    t = vertices[faces] - c
    return float(np.einsum("ij,ij->i", t[:, 0], np.cross(t[:, 1], t[:, 2])).sum() / 6.0)


def topology(faces: np.ndarray, n_vertices: int) -> dict[str, Any]:
    """Euler characteristic, connected components, watertightness (every edge in exactly two
    faces) and consistent winding (every directed edge once) of a triangle surface."""
    from scipy import sparse
    from scipy.sparse.csgraph import connected_components

    heads = faces.ravel()
    tails = np.roll(faces, -1, axis=1).ravel()
    undirected = np.unique(np.minimum(heads, tails) * n_vertices + np.maximum(heads, tails),
                           return_counts=True)[1]
    directed = np.unique(heads * n_vertices + tails, return_counts=True)[1]
    used = np.unique(heads)
    graph = sparse.coo_matrix((np.ones(len(heads), dtype=np.int8), (heads, tails)),
                              shape=(n_vertices, n_vertices))
    _, labels = connected_components(graph, directed=False)
    n_comp_used = len(np.unique(labels[used]))
    return {"euler": int(len(used) - len(undirected) + len(faces)), "components": int(n_comp_used),
            "watertight": bool(np.all(undirected == 2)), "oriented": bool(np.all(directed == 1)),
            "unused_vertices": int(n_vertices - len(used))}


# ------------------------------------------------------------------------------------------
# Reference layouts (HuBMAP CCF collecting systems of the Visible Human Female, CC BY 4.0)
HUBMAP_FILES = {"left": "VH_F_Ureter_L.glb", "right": "VH_F_Ureter_R.glb"}
HUBMAP_ATTRIBUTION = ("HuBMAP CCF 3D Reference Object Library (Browne, Schlehlein, Herr, Quardokus, "
                      "Bueckle, Borner 2022), Visible Human Female ureter models, CC BY 4.0")
# glTF scene axes of the HuBMAP models: x patient-left, y superior, z anterior (metres).
_GLTF_TO_RAS = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


@dataclass(frozen=True)
class Template:
    """A reference collecting-system layout in kidney-local mm (u medial, v anterior, w superior;
    origin at the centre of the calyx tips' bounding box)."""

    source: str
    side: str
    pelvis_center: np.ndarray
    pelvis_axes: np.ndarray           # (3, 3) rows: principal axes
    pelvis_semi: np.ndarray           # (3,) semi-axes from the vertex covariance
    pelvis_ap_axis: int               # the principal axis closest to anterior-posterior
    branches: np.ndarray              # (n_major, 3) major calyx centroids
    tips: tuple[np.ndarray, ...]      # per major calyx: (n_minor, 3) minor calyx ends
    upj: np.ndarray                   # first point of the ureter centreline
    ureter: np.ndarray                # (K, 3) proximal ureter centreline from the UPJ down
    kidney_axes: np.ndarray           # (3, 3) rows: principal axes of the tips, ordered like u, v, w

    def scaled(self, factor: float, rng: np.random.Generator) -> "Template":
        """Every position times `factor` about the origin, calyx points jittered by 1 mm (sd)."""
        def jitter(p: np.ndarray) -> np.ndarray:
            return p * factor + rng.normal(0.0, 1.0, np.shape(p))
        return replace(self, pelvis_center=self.pelvis_center * factor, pelvis_semi=self.pelvis_semi * factor,
                       branches=jitter(self.branches), tips=tuple(jitter(t) for t in self.tips),
                       upj=self.upj * factor, ureter=self.ureter * factor)

    def kidney_semi_axes(self, parenchyma_mm: float) -> np.ndarray:
        """Semi-axes (along `kidney_axes`) of the origin-centred ellipsoid that holds every tip at least
        `parenchyma_mm` inside its surface (the cortex over the papillae)."""
        tips = np.vstack(self.tips) @ self.kidney_axes.T
        inner = np.abs(tips).max(axis=0) + 1.0
        excess = np.sqrt(((tips / inner) ** 2).sum(axis=1)).max()
        return inner * max(excess, 1.0) * 1.02 + parenchyma_mm


def load_hubmap_template(path: str | os.PathLike) -> Template:
    """Read a HuBMAP CCF ureter scene (glTF binary with named pieces `..._renal_pelvis_*`,
    `..._major_calyx_*`, `..._minor_calyx_*`, `..._ureter`) into a `Template`.

    Minor calyces join the nearest major calyx; a minor calyx's end is its vertex farthest from
    that major calyx; the ureter centreline is the centroid of 3 mm slabs along w over the 70 mm
    below the pelvis.  Raises ValueError naming what is missing."""
    import trimesh

    path = os.fspath(path)
    scene = trimesh.load(path, force="scene")
    parts: dict[str, np.ndarray] = {}
    for node in scene.graph.nodes_geometry:
        transform, name = scene.graph[node]
        v = trimesh.transform_points(scene.geometry[name].vertices, transform) * 1000.0
        parts[name.lower()] = v @ _GLTF_TO_RAS.T
    pelvis = [v for n, v in parts.items() if "renal_pelvis" in n]
    majors = [v for n, v in sorted(parts.items()) if "major_calyx" in n]
    minors = [v for n, v in sorted(parts.items()) if "minor_calyx" in n]
    ureter = [v for n, v in parts.items() if n.endswith("ureter")]
    if len(pelvis) != 1 or not majors or len(minors) < 2 or len(ureter) != 1:
        raise ValueError(f"{path}: expected one renal pelvis, major and minor calyces and one ureter; "
                         f"found {sorted(parts)}")
    centre_p = pelvis[0].mean(axis=0)
    side = "left" if centre_p[0] < 0 else "right"          # RAS: the patient's left is -x
    mirror = np.array([1.0 if side == "left" else -1.0, 1.0, 1.0])
    branch_body = np.array([m.mean(axis=0) for m in majors])
    owner = [int(np.argmin(np.linalg.norm(branch_body - m.mean(axis=0), axis=1))) for m in minors]
    tip_body = np.array([m[np.argmax(np.linalg.norm(m - branch_body[o], axis=1))] for m, o in zip(minors, owner)])
    origin = 0.5 * (tip_body.min(axis=0) + tip_body.max(axis=0))

    def local(p: np.ndarray) -> np.ndarray:
        return (np.asarray(p) - origin) * mirror

    pel = local(pelvis[0])
    c = pel.mean(axis=0)
    eigval, eigvec = np.linalg.eigh(np.cov((pel - c).T))
    axes = eigvec.T
    ur = local(ureter[0])
    top = ur[np.argmin(np.linalg.norm(ur - c, axis=1))]
    below = ur[(ur[:, 2] <= top[2]) & (ur[:, 2] > top[2] - 70.0)]
    slab = np.floor((top[2] - below[:, 2]) / 3.0).astype(int)
    centreline = np.array([below[slab == k].mean(axis=0) for k in np.unique(slab)])
    kept = [j for j in range(len(majors)) if j in owner]
    tips_local = np.array([local(t) for t in tip_body])
    _, vec = np.linalg.eigh(np.cov(tips_local.T))
    order = [int(np.argmax(np.abs(vec[d]))) for d in range(3)]   # PCA axis closest to u, v, w
    if len(set(order)) == 3:
        k_axes = vec[:, order].T
        k_axes *= np.sign(np.diag(k_axes))[:, None]
    else:                                                        # no clear assignment: local axes
        k_axes = np.eye(3)
    tips = tuple(np.array([local(t) for t, o in zip(tip_body, owner) if o == j]) for j in kept)
    return Template(source=os.path.basename(path), side=side, pelvis_center=c, pelvis_axes=axes,
                    pelvis_semi=np.sqrt(3.0 * np.maximum(eigval, 1e-6)),
                    pelvis_ap_axis=int(np.argmax(np.abs(axes[:, 1]))),
                    branches=np.array([local(branch_body[j]) for j in kept]), tips=tips,
                    upj=centreline[0], ureter=centreline, kidney_axes=k_axes)
