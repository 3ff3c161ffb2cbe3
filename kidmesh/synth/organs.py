"""The abdomen around the kidneys as labelled shapes: body wall, spine, muscles, great vessels,
liver, spleen, gallbladder, stomach, duodenum, colon, small bowel, arms.

World frame (RAS mm): x towards the patient's right, y anterior, z superior; the body's long
axis is z, the body cross-section is centred on (0, 0) and z = 0 is the disc between the first
and second lumbar vertebrae (the kidneys' hila lie near it).  Sizes follow the body width W
(children 0-16 years: W about 150-320 mm).  `Canvas` paints shapes (`kidmesh.phantom.shapes`,
SDF < 0 inside) or cross-sections extruded along z (`Section`) into a uint8 label volume
(`kidmesh.synth.labels`), each only inside its bounding box and, where asked, only onto
given labels; what is painted later wins.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from kidmesh.phantom.curves import random_rotation, resample_polyline, unit
from kidmesh.phantom.shapes import Ellipsoid, Grid, Shape, SmoothSubtract, SmoothUnion, Tube
from kidmesh.synth.labels import INDEX, LABELS

Intervals = tuple[tuple[float, float], ...]

AIR, SOFT, SUBCUT, VISCERAL, MUSCLE = (INDEX[n] for n in ("air", "soft_tissue", "subcutaneous_fat",
                                                         "visceral_fat", "muscle"))
BOWEL_WALL, BOWEL_FLUID, BOWEL_GAS, STOMACH = (INDEX[n] for n in ("bowel_wall", "bowel_fluid", "bowel_gas",
                                                                  "stomach"))
LIVER, SPLEEN, GALLBLADDER = INDEX["liver"], INDEX["spleen"], INDEX["gallbladder"]
BONE, CSF, BLOOD = INDEX["bone"], INDEX["csf"], INDEX["blood"]
BOWEL = (BOWEL_WALL, BOWEL_FLUID, BOWEL_GAS)
#: what hollow and solid organs may be painted over (not the wall, spine, vessels or kidneys)
LOOSE = (SOFT, VISCERAL) + BOWEL + (STOMACH,)
#: everything inside the body but bone and spinal canal
NOT_SKELETON = tuple(k for k in range(len(LABELS)) if k not in (AIR, BONE, CSF))


def draw_from(rng: np.random.Generator, intervals: Intervals, lo: float = -math.inf,
              hi: float = math.inf) -> float:
    """A value uniform over the union of `intervals` ((a, b), ...) cut to [lo, hi]; where the cut
    union is empty, the interval end nearest to [lo, hi].  Uses one draw of `rng` either way."""
    u = rng.random()
    pieces = [(max(a, lo), min(b, hi)) for a, b in intervals if max(a, lo) <= min(b, hi)]
    if not pieces:
        ends = [e for pair in intervals for e in pair]
        return float(min(ends, key=lambda e: max(lo - e, e - hi)))
    t = u * sum(b - a for a, b in pieces)
    for a, b in pieces:
        if t <= b - a:
            return float(a + t)
        t -= b - a
    return float(pieces[-1][1])


def scaled_shape(shape: Shape, factor: float) -> Shape:
    """`shape` scaled about the origin by `factor` > 0: its SDF is factor * SDF(x / factor), again a
    distance bound, and every smooth blend widens by the same factor."""
    if isinstance(shape, Ellipsoid):
        return Ellipsoid(shape.center * factor, shape.axes, shape.radii * factor)
    if isinstance(shape, Tube):
        return Tube(shape.points * factor, shape.radii * factor)
    if isinstance(shape, SmoothUnion):
        return SmoothUnion(tuple(scaled_shape(c, factor) for c in shape.children),
                           tuple(k * factor for k in shape.blends))
    if isinstance(shape, SmoothSubtract):
        return SmoothSubtract(scaled_shape(shape.base, factor), tuple(scaled_shape(c, factor) for c in shape.cutters),
                              tuple(k * factor for k in shape.blends))
    raise TypeError(f"cannot scale a {type(shape).__name__}")


def smooth_path(points: np.ndarray, step: float = 2.0, smooth_mm: float = 10.0) -> np.ndarray:
    """A polyline through `points` (K, 3) mm resampled every `step` mm and smoothed by a Gaussian
    of `smooth_mm` along its length (corners rounded, ends kept nearly in place): (M, 3)."""
    dense, _ = resample_polyline(np.asarray(points, dtype=np.float64), step)
    if smooth_mm > 0 and len(dense) > 3:
        dense = ndimage.gaussian_filter1d(dense, smooth_mm / step, axis=0, mode="nearest")
    return resample_polyline(dense, step)[0]


def tube_along(points: np.ndarray, radius: float) -> Tube:
    """A tube of constant `radius` mm along the smoothed path through `points` (K, 3)."""
    path = smooth_path(points, step=max(1.0, min(3.0, radius)))
    return Tube(path, np.full(len(path), float(radius)))


def axes_along(direction: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Orthonormal rows (3, 3) whose last row is `direction`, the other two turned at random."""
    w = unit(direction)
    a = unit(np.cross(w, unit(rng.normal(size=3))))
    return np.array([a, np.cross(w, a), w])


@dataclass(frozen=True)
class Section:
    """A superellipse |x - cx|^p / a^p + |y - cy|^p / b^p < 1 in the x-y plane (mm), extruded along z."""

    cx: float
    cy: float
    a: float
    b: float
    p: float = 2.0

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        return (np.abs(x - self.cx) / self.a) ** self.p + (np.abs(y - self.cy) / self.b) ** self.p < 1.0

    def inset(self, front: float, side: float, back: float) -> Section:
        """The section shrunk by `front` mm anteriorly (+y), `side` laterally and `back` posteriorly."""
        return Section(self.cx, self.cy + 0.5 * (back - front), self.a - side, self.b - 0.5 * (front + back), self.p)

    def half_width_at(self, y: float) -> float:
        """Half the section's width (mm) at height y (0 outside)."""
        t = abs(y - self.cy) / self.b
        return 0.0 if t >= 1 else self.a * (1.0 - t ** self.p) ** (1.0 / self.p)

    def front(self) -> float:
        return self.cy + self.b

    def back(self) -> float:
        return self.cy - self.b


def _lookup(labels: tuple[int, ...]) -> np.ndarray:
    table = np.zeros(256, dtype=bool)
    table[list(labels)] = True
    return table


@dataclass
class Canvas:
    """The label volume being painted: voxel (i, j, k) centre = node (i, j, k) of `grid` (world mm)."""

    grid: Grid
    labels: np.ndarray

    @classmethod
    def empty(cls, grid: Grid) -> Canvas:
        return cls(grid, np.zeros(grid.shape, dtype=np.uint8))

    @property
    def spacing(self) -> float:
        return float(self.grid.spacing[0])

    def field(self, shape: Shape, far: float | None = None) -> tuple[tuple[slice, ...], np.ndarray] | None:
        """(index box, SDF on it, float32 clamped to +-far) of `shape` over its bounding box."""
        lo, hi = shape.bbox()
        box = self.grid.index_box(lo, hi)
        if box is None:
            return None
        return box, shape.eval_box(self.grid, box, self.spacing if far is None else far)

    def put(self, box: tuple[slice, ...], inside: np.ndarray, label: int, onto: tuple[int, ...] | None = None) -> None:
        """labels[box][inside] = label, only where the current label is in `onto` (any if None)."""
        view = self.labels[box]
        if onto is not None:
            inside = inside & _lookup(onto)[view]
        view[inside] = label

    def paint(self, shape: Shape, label: int, onto: tuple[int, ...] | None = None) -> tuple | None:
        """Paint the inside of `shape`; returns (box, inside mask) or None when it misses the grid."""
        hit = self.field(shape)
        if hit is None:
            return None
        box, d = hit
        self.put(box, d < 0, label, onto)
        return box, d < 0

    def paint_hollow(self, shape: Shape, wall_mm: float, lumen_label: int, gas_above_mm: float,
                     onto: tuple[int, ...] | None = LOOSE) -> None:
        """A hollow organ: `wall_mm` of bowel wall inside the surface, the lumen `lumen_label`
        except gas where y > gas_above_mm (the anterior side is up for a supine patient)."""
        hit = self.field(shape, far=wall_mm + self.spacing)
        if hit is None:
            return
        box, d = hit
        self.put(box, d < 0, BOWEL_WALL, onto)
        lumen = d < -wall_mm
        _, y, _ = self.grid.axes(box)
        gas = lumen & (y > gas_above_mm)
        self.put(box, lumen & ~gas, lumen_label, (BOWEL_WALL,))
        self.put(box, gas, BOWEL_GAS, (BOWEL_WALL,))

    def paint_section(self, section: Section, label: int, onto: tuple[int, ...] | None = None,
                      hole: Section | None = None, z_range: tuple[float, float] = (-math.inf, math.inf)) -> None:
        """Paint `section` (less `hole`) over the slices with z in z_range."""
        lo = np.array([section.cx - section.a, section.cy - section.b, z_range[0]])
        hi = np.array([section.cx + section.a, section.cy + section.b, z_range[1]])
        box = self.grid.index_box(lo, hi)
        if box is None:
            return
        x, y, _ = self.grid.axes(box)
        mask = section.inside(x[:, :, 0], y[:, :, 0])
        if hole is not None:
            mask &= ~hole.inside(x[:, :, 0], y[:, :, 0])
        shape = tuple(s.stop - s.start for s in box)
        self.put(box, np.broadcast_to(mask[:, :, None], shape), label, onto)


@dataclass(frozen=True)
class KidneySite:
    """Where a kidney sits in the world (mm): its centre, the box of kidney and collecting system
    (lo, hi (3,)) and its hilum (the pelvis centre)."""

    side: str
    centre: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    hilum: np.ndarray


@dataclass(frozen=True)
class Arm:
    outline: Section
    fat_mm: float
    bone: Section


@dataclass(frozen=True)
class Body:
    """The drawn body (mm): outline, wall layers (anterior, lateral, posterior), spine, muscles,
    great vessels, arms (right, left: None where absent) and the field of view in x and y."""

    outline: Section
    fat_mm: tuple[float, float, float]
    wall_mm: tuple[float, float, float]
    vertebra: Section
    canal: Section
    arch_mm: float
    spinous_mm: float
    transverse_mm: float
    vertebra_height_mm: float
    disc_height_mm: float
    psoas_mm: float
    aorta: Section
    vena_cava: Section
    arms: tuple[Arm | None, Arm | None]
    fov_lo: np.ndarray
    fov_hi: np.ndarray

    @property
    def width_mm(self) -> float:
        return 2.0 * self.outline.a

    def under_fat(self) -> Section:
        return self.outline.inset(*self.fat_mm)

    def cavity(self) -> Section:
        """Inside the abdominal wall muscle."""
        return self.under_fat().inset(*self.wall_mm)

    def params(self) -> dict[str, Any]:
        return {"width_mm": round(2 * self.outline.a, 2), "depth_mm": round(2 * self.outline.b, 2),
                "outline_exponent": round(self.outline.p, 3),
                "subcutaneous_fat_mm": [round(v, 2) for v in self.fat_mm],
                "wall_muscle_mm": [round(v, 2) for v in self.wall_mm],
                "vertebral_body_mm": [round(2 * self.vertebra.a, 2), round(2 * self.vertebra.b, 2)],
                "spinal_canal_diameter_mm": round(2 * self.canal.a, 2),
                "aorta_diameter_mm": round(2 * self.aorta.a, 2),
                "arms": [side for side, arm in zip(("right", "left"), self.arms) if arm is not None]}


# Coefficients of W in draw_body; the kidney-room bound of the body width uses their maxima.
VERTEBRA_HALF_WIDTH = (0.045, 0.06)
PSOAS_RADIUS = (0.02, 0.035)
WALL_MUSCLE = (0.012, 0.03)
MEDIAL_GAP_PSOAS = (0.8, 1.8)          # the kidney's medial edge: this many psoas radii past the vertebra


def _min_width(lateral_need_mm: float) -> float:
    """Smallest body width (mm) whose cavity holds a kidney `lateral_need_mm` wide beside the spine."""
    coeff = 0.5 - VERTEBRA_HALF_WIDTH[1] - MEDIAL_GAP_PSOAS[1] * PSOAS_RADIUS[1] - WALL_MUSCLE[1]
    return (lateral_need_mm + 5.0) / coeff


def draw_body(rng: np.random.Generator, widths: Intervals, depths: Intervals, fats: Intervals,
              arm_probability: float, lateral_need_mm: float, ap_need_mm: float) -> Body:
    """Draw the body so that kidneys `lateral_need_mm` wide (medial to lateral edge) and
    `ap_need_mm` deep fit beside the spine: the width from `widths` cut to what they need, the
    depth from `depths` within 0.6-0.95 of the width, the lateral subcutaneous fat from `fats`
    (anterior x1.0-1.5, posterior x0.7-1.1, kept inside the range)."""
    w = draw_from(rng, widths, lo=_min_width(lateral_need_mm))
    d = draw_from(rng, depths, lo=max(0.6 * w, ap_need_mm + 60.0), hi=max(0.95 * w, ap_need_mm + 60.0))
    a, b = 0.5 * w, 0.5 * d
    outline = Section(0.0, 0.0, a, b, rng.uniform(2.0, 2.6))
    r_vx = w * rng.uniform(*VERTEBRA_HALF_WIDTH)
    r_vy = r_vx * rng.uniform(0.75, 0.9)
    psoas = w * rng.uniform(*PSOAS_RADIUS)
    wall_side = w * rng.uniform(*WALL_MUSCLE)
    wall = (wall_side * rng.uniform(1.0, 1.4), wall_side, wall_side * rng.uniform(0.8, 1.2))
    room = a - r_vx - MEDIAL_GAP_PSOAS[1] * psoas - lateral_need_mm - wall_side - 3.0
    f_lo, f_hi = min(x for x, _ in fats), max(x for _, x in fats)
    fat_side = draw_from(rng, fats, hi=max(room, f_lo))
    fat = (float(np.clip(fat_side * rng.uniform(1.0, 1.5), f_lo, f_hi)), fat_side,
           float(np.clip(fat_side * rng.uniform(0.7, 1.1), f_lo, f_hi)))
    r_canal = r_vx * rng.uniform(0.35, 0.45)
    arch = r_canal * rng.uniform(0.35, 0.5)
    spinous = r_vx * rng.uniform(0.6, 1.0)
    # Back to front: skin, fat, muscle, spinous process, arch, canal, vertebral body.
    y_canal = -b + fat[2] + wall[2] + spinous + arch + r_canal + rng.uniform(0.0, 0.03) * d
    y_vert = y_canal + r_canal + rng.uniform(1.0, 3.0) + r_vy
    r_ao = w * rng.uniform(0.018, 0.028)
    aorta = Section(-r_vx * rng.uniform(0.1, 0.6), y_vert + r_vy + r_ao + rng.uniform(1.0, 4.0), r_ao, r_ao)
    r_ivc = w * rng.uniform(0.022, 0.035)
    ry_ivc = r_ivc * rng.uniform(0.5, 0.8)
    vena_cava = Section(r_vx * rng.uniform(0.4, 1.1), y_vert + r_vy + ry_ivc + rng.uniform(0.5, 4.0), r_ivc, ry_ivc)
    y_margins = (rng.uniform(3.0, 15.0), rng.uniform(3.0, 15.0))
    (right, x_hi), (left, x_lo) = (_draw_arm(rng, sign, outline, fat_side, arm_probability) for sign in (1.0, -1.0))
    vertebra_height = w * rng.uniform(0.07, 0.09)
    return Body(outline, fat, wall, Section(0.0, y_vert, r_vx, r_vy), Section(0.0, y_canal, r_canal, r_canal),
                arch, spinous, r_vx * rng.uniform(0.8, 1.2), vertebra_height,
                vertebra_height * rng.uniform(0.25, 0.35), psoas, aorta, vena_cava, (right, left),
                np.array([-x_lo, -b - y_margins[0]]), np.array([x_hi, b + y_margins[1]]))


def _draw_arm(rng: np.random.Generator, sign: float, outline: Section, fat_side: float,
              probability: float) -> tuple[Arm | None, float]:
    """The arm on the side `sign` (+1 right) with `probability`, and how far (mm) the field of
    view reaches on that side: through the arm when there is one, else 3-20 mm past the skin."""
    a, w = outline.a, 2.0 * outline.a
    if rng.random() >= probability:
        return None, a + rng.uniform(3.0, 20.0)
    r_ax = w * rng.uniform(0.09, 0.13)
    gap = rng.uniform(0.0, 15.0)
    cx = sign * (a + gap + r_ax)
    arm_outline = Section(cx, outline.b * rng.uniform(-0.4, 0.1), r_ax, r_ax * rng.uniform(0.9, 1.3))
    r_bone = r_ax * rng.uniform(0.15, 0.22)
    bone = Section(cx + rng.uniform(-0.2, 0.2) * r_ax, arm_outline.cy + rng.uniform(-0.2, 0.2) * r_ax, r_bone, r_bone)
    arm = Arm(arm_outline, max(1.5, fat_side * rng.uniform(0.3, 0.7)), bone)
    return arm, a + gap + 2 * r_ax * rng.uniform(0.25, 0.8)


# ------------------------------------------------------------------------------------------
# Painting the abdomen

def paint_bowel(canvas: Canvas, rng: np.random.Generator, tube: Tube, radius: float, gas_probability: float) -> str:
    """Paint a bowel segment with a random content: gas, gas over fluid (an air-fluid level),
    fluid, or collapsed (thick wall, slit lumen).  Returns the content drawn."""
    wall = max(1.0, radius * rng.uniform(0.12, 0.25))
    u, level = rng.random(), float(tube.points[:, 1].mean() + radius * rng.uniform(-0.5, 0.5))
    if u < gas_probability:
        kind, gas_above = ("gas", -math.inf) if rng.random() < 0.5 else ("mixed", level)
    elif rng.random() < 0.8:
        kind, gas_above = "fluid", math.inf
    else:
        kind, gas_above, wall = "collapsed", math.inf, 0.7 * radius
    canvas.paint_hollow(tube, wall, BOWEL_FLUID, gas_above)
    return kind


def _bowel_path(rng: np.random.Generator, region: Section, y_min: float, z_range: tuple[float, float],
                radius: float, length: float, step: float = 2.0) -> np.ndarray | None:
    """A smooth random walk (K, 3) of `length` mm inside `region` anterior to y_min: bends of
    radius about 2.5 x the bowel radius; turned back towards the middle where it would leave."""
    def ok(p: np.ndarray) -> bool:
        return bool(region.inside(p[0], p[1]) and p[1] > y_min and z_range[0] <= p[2] <= z_range[1])

    for _ in range(60):
        p = np.array([rng.uniform(region.cx - region.a, region.cx + region.a),
                      rng.uniform(region.cy - region.b, region.cy + region.b), rng.uniform(*z_range)])
        if ok(p):
            break
    else:
        return None
    middle = np.array([region.cx, max(region.cy, y_min + 0.5 * (region.front() - y_min)), 0.5 * sum(z_range)])
    heading, points, turn = unit(rng.normal(size=3)), [p], step / (2.5 * radius)
    for _ in range(max(int(length / step), 2)):
        heading = unit(heading + turn * rng.normal(size=3))
        if not ok(p + step * heading):
            heading = unit(unit(middle - p) + 0.3 * rng.normal(size=3))
        p = p + step * heading
        points.append(p)
    return np.array(points)


def _paint_fat_and_bowel(canvas: Canvas, body: Body, sites: dict[str, KidneySite], rng: np.random.Generator,
                         bowel_loops: tuple[int, int], gas_probability: float) -> dict[str, Any]:
    """Retroperitoneal and mesenteric fat, the colon frame and the small-bowel loops."""
    cav, w = body.cavity(), body.width_mm
    z0, z1 = canvas.grid.origin[2], canvas.grid.upper()[2]
    depth = 2 * body.outline.b
    retro = Section(0.0, body.vertebra.cy, cav.a * rng.uniform(0.55, 0.85), depth * rng.uniform(0.08, 0.16))
    canvas.paint_section(retro, VISCERAL, onto=(SOFT,))
    y_front = max(body.aorta.front(), body.vena_cava.front())
    n_fat = int(rng.integers(0, 3 + round(6 * body.fat_mm[1] / 25.0)))
    for _ in range(n_fat):
        c = np.array([cav.cx + cav.a * rng.uniform(-0.7, 0.7), rng.uniform(y_front, cav.front()), rng.uniform(z0, z1)])
        canvas.paint(Ellipsoid(c, random_rotation(rng, 90.0), w * rng.uniform(0.04, 0.1, 3)), VISCERAL, onto=(SOFT,))
    right, left = sites["right"], sites["left"]
    colon = None
    if rng.random() < 0.9:
        r_c = w * rng.uniform(0.03, 0.05)

        def beside(site: KidneySite, sign: float) -> tuple[float, float]:
            y = site.centre[1] + (site.hi[1] - site.centre[1]) * rng.uniform(0.8, 1.3)
            x = sign * min(abs(site.hi[0] if sign > 0 else site.lo[0]) * rng.uniform(0.7, 1.0),
                           cav.half_width_at(y) - r_c - 3.0)
            return x, y

        (xr, yr), (xl, yl) = beside(right, 1.0), beside(left, -1.0)
        z_hepatic, z_splenic = right.hi[2] + rng.uniform(-20.0, 20.0), left.hi[2] + rng.uniform(0.0, 30.0)
        middle = [cav.cx + cav.a * rng.uniform(-0.2, 0.2), cav.cy + cav.b * rng.uniform(0.4, 0.75),
                  min(z_hepatic, z_splenic) - rng.uniform(10.0, 60.0)]
        frame = np.array([[xr, yr, z0 - 30.0], [xr, yr, z_hepatic], middle, [xl, yl, z_splenic], [xl, yl, z0 - 30.0]])
        colon = paint_bowel(canvas, rng, tube_along(frame, r_c), r_c, min(1.0, gas_probability + 0.3))
    n_loops = int(rng.integers(bowel_loops[0], bowel_loops[1] + 1))
    contents = []
    for _ in range(n_loops):
        r = w * rng.uniform(0.02, 0.04)
        path = _bowel_path(rng, cav.inset(r + 2, r + 2, r + 2), y_front + r + 3.0, (z0 - 10.0, z1 + 10.0), r,
                           w * rng.uniform(1.0, 2.5), step=max(2.0, 0.5 * r))
        if path is not None:
            contents.append(paint_bowel(canvas, rng, Tube(path, np.full(len(path), r)), r, gas_probability))
    return {"mesenteric_fat_blobs": n_fat, "colon": colon, "bowel_loops": len(contents), "bowel_contents": contents}


def _paint_upper_gut(canvas: Canvas, body: Body, sites: dict[str, KidneySite], rng: np.random.Generator,
                     stomach_fill: Intervals, gas_probability: float) -> dict[str, Any]:
    """The stomach (fluid contents of a drawn filling, sometimes a gas cap) in the left upper
    quadrant and the duodenal C-loop from the pylorus past the right hilum across the aorta."""
    cav, w, right, left = body.cavity(), body.width_mm, sites["right"], sites["left"]
    fill = draw_from(rng, stomach_fill)
    r = w * (0.035 + 0.075 * fill)
    centre = np.array([cav.cx - cav.a * rng.uniform(0.15, 0.4), cav.cy + cav.b * rng.uniform(0.2, 0.45),
                       left.hi[2] + w * rng.uniform(-0.05, 0.1)])
    radii = r * np.array([rng.uniform(0.9, 1.2), rng.uniform(0.7, 1.0), rng.uniform(1.2, 1.6)])
    pylorus = np.array([cav.cx + cav.a * rng.uniform(0.05, 0.2), cav.cy + cav.b * rng.uniform(0.3, 0.5),
                        centre[2] - radii[2] * rng.uniform(0.6, 1.0)])
    antrum = smooth_path(np.array([centre, 0.5 * (centre + pylorus) - [0.0, 0.0, 0.4 * radii[2]], pylorus]))
    antrum_radii = np.linspace(0.6 * r, 0.35 * r, len(antrum))
    stomach = SmoothUnion((Ellipsoid(centre, random_rotation(rng, 20.0), radii), Tube(antrum, antrum_radii)),
                          (0.0, 0.5 * r))
    wall = max(1.5, w * rng.uniform(0.008, 0.015), 0.5 * r if fill < 0.1 else 0.0)
    gas = rng.random() < gas_probability
    canvas.paint_hollow(stomach, wall, STOMACH, centre[1] + radii[1] * rng.uniform(0.2, 0.7) if gas else math.inf)

    r_d = w * rng.uniform(0.015, 0.03)
    half = 0.5 * (right.hi[2] - right.lo[2])
    x_d = right.hilum[0] * rng.uniform(0.7, 1.0)
    y_d = right.hi[1] + r_d + rng.uniform(0.0, 6.0)
    y_cross = max(body.aorta.front(), body.vena_cava.front()) + r_d + rng.uniform(2.0, 8.0)
    p2 = [x_d, y_d, right.centre[2] - half * rng.uniform(0.3, 0.6)]
    p3 = [-body.vertebra.a * rng.uniform(0.3, 1.0), y_cross, p2[2] - rng.uniform(0.0, 10.0)]
    p4 = [p3[0] - w * rng.uniform(0.03, 0.06), p3[1] + rng.uniform(0.0, 10.0), p3[2] + w * rng.uniform(0.05, 0.1)]
    duodenum = tube_along(np.array([pylorus, [x_d, y_d, pylorus[2]], p2, p3, p4]), r_d)
    content = paint_bowel(canvas, rng, duodenum, r_d, gas_probability)
    return {"stomach_fill": round(fill, 3), "stomach_gas": bool(gas), "duodenum": content}


def _paint_solid_organs(canvas: Canvas, body: Body, sites: dict[str, KidneySite], rng: np.random.Generator,
                        gallbladder_probability: float) -> dict[str, Any]:
    """Liver (right and left lobe) above the right kidney, the gallbladder below it, the spleen
    above and behind the left kidney."""
    cav, w, right, left = body.cavity(), body.width_mm, sites["right"], sites["left"]
    r_z = w * rng.uniform(0.22, 0.32)
    z_tip = right.centre[2] + 0.5 * (right.hi[2] - right.lo[2]) * rng.uniform(-0.3, 0.5)
    c_right = np.array([cav.cx + cav.a * rng.uniform(0.3, 0.45), cav.cy + cav.b * rng.uniform(-0.1, 0.25), z_tip + r_z])
    right_lobe = Ellipsoid(c_right, random_rotation(rng, 15.0),
                           np.array([cav.a * rng.uniform(0.4, 0.55), cav.b * rng.uniform(0.55, 0.75), r_z]))
    c_left = np.array([cav.cx - cav.a * rng.uniform(0.0, 0.25), cav.cy + cav.b * rng.uniform(0.3, 0.5),
                       c_right[2] + r_z * rng.uniform(0.1, 0.3)])
    left_lobe = Ellipsoid(c_left, random_rotation(rng, 15.0), np.array(
        [cav.a * rng.uniform(0.3, 0.45), cav.b * rng.uniform(0.2, 0.35), r_z * rng.uniform(0.4, 0.6)]))
    canvas.paint(SmoothUnion((right_lobe, left_lobe), (0.0, 10.0)), LIVER, onto=LOOSE)
    gallbladder = rng.random() < gallbladder_probability
    if gallbladder:
        length = w * rng.uniform(0.05, 0.1)
        short = length * rng.uniform(0.3, 0.5)
        c = np.array([cav.cx + cav.a * rng.uniform(0.05, 0.3), cav.cy + cav.b * rng.uniform(0.25, 0.55),
                      z_tip + r_z * rng.uniform(0.0, 0.6)])
        axes = axes_along(np.array([rng.uniform(-0.3, 0.3), rng.uniform(0.3, 0.8), -1.0]), rng)
        canvas.paint(Ellipsoid(c, axes, np.array([short, short * rng.uniform(0.8, 1.0), length])), GALLBLADDER,
                     onto=LOOSE + (LIVER,))
    c = np.array([cav.cx - cav.a * rng.uniform(0.55, 0.75), cav.cy - cav.b * rng.uniform(0.0, 0.35),
                  left.hi[2] + w * rng.uniform(-0.08, 0.08)])
    spleen = Ellipsoid(c, random_rotation(rng, 30.0), w * np.array(
        [rng.uniform(0.035, 0.055), rng.uniform(0.07, 0.1), rng.uniform(0.09, 0.13)]))
    canvas.paint(spleen, SPLEEN, onto=LOOSE)
    return {"gallbladder": bool(gallbladder)}


def _paint_muscles_and_wall(canvas: Canvas, body: Body, rng: np.random.Generator) -> None:
    """Psoas (growing towards the pelvis) and quadratus lumborum beside the spine, then the body
    wall (subcutaneous fat over the wall muscle, clipping what lies under it), then the
    paraspinal muscles behind the transverse processes."""
    w, v, canal = body.width_mm, body.vertebra, body.canal
    z0, z1 = canvas.grid.origin[2] - 10.0, canvas.grid.upper()[2] + 10.0
    z = np.arange(z0, z1 + 3.0, 3.0)
    r = body.psoas_mm * np.clip(1.0 - z / (4.0 * (body.vertebra_height_mm + body.disc_height_mm)), 0.25, 1.8)
    r_ql = w * rng.uniform(0.015, 0.028)
    for sign in (1.0, -1.0):
        psoas = np.stack([sign * (v.a + 0.7 * r), np.full_like(z, v.cy + 0.1 * v.b), z], axis=1)
        canvas.paint(Tube(psoas, r), MUSCLE, onto=NOT_SKELETON)
        x_ql = sign * (v.a + 2.2 * body.psoas_mm + rng.uniform(0.0, 10.0))
        y_ql = canal.cy + rng.uniform(-0.3, 0.3) * canal.a
        canvas.paint(Tube(np.array([[x_ql, y_ql, z0], [x_ql, y_ql, z1]]), np.full(2, r_ql)), MUSCLE, onto=NOT_SKELETON)
    under = body.under_fat()
    canvas.paint_section(body.outline, SUBCUT, hole=under)
    canvas.paint_section(under, MUSCLE, hole=body.cavity())
    back = under.back()
    span = canal.cy + canal.a - back
    for sign in (1.0, -1.0):
        a = w * rng.uniform(0.045, 0.065)
        x = sign * (canal.a + body.arch_mm + a * rng.uniform(0.9, 1.1))
        section = Section(x, back + 0.5 * span, a, 0.55 * span)
        canvas.paint_section(section, MUSCLE, onto=tuple(k for k in NOT_SKELETON if k != SUBCUT))


def _paint_spine(canvas: Canvas, body: Body, rng: np.random.Generator) -> int:
    """Vertebral bodies (bone) with their discs, the bony arch with spinous and transverse
    processes, the spinal canal (CSF), the 11th and 12th ribs where the field reaches them,
    the aorta and the vena cava.  Returns the number of ribs drawn."""
    v, canal, arch = body.vertebra, body.canal, body.arch_mm
    inside = tuple(k for k in range(len(LABELS)) if k != AIR)
    canvas.paint_section(v, BONE, onto=inside)
    period = body.vertebra_height_mm + body.disc_height_mm
    z0, z1 = canvas.grid.origin[2], canvas.grid.upper()[2]
    for k in range(math.floor(z0 / period) - 1, math.ceil(z1 / period) + 2):
        canvas.paint_section(v, SOFT, onto=(BONE,), z_range=(k * period - 0.5 * body.disc_height_mm,
                                                             k * period + 0.5 * body.disc_height_mm))
    ring = canal.a + arch
    canvas.paint_section(Section(0.0, canal.cy, ring, ring), BONE, onto=inside)
    canvas.paint_section(Section(0.0, 0.5 * (canal.cy + v.cy), 0.8 * ring, 0.5 * (v.cy - canal.cy)), BONE, onto=inside)
    canvas.paint_section(Section(0.0, canal.cy - ring - 0.5 * body.spinous_mm, 0.8 * arch,
                                 0.5 * body.spinous_mm + arch), BONE, onto=inside)
    for sign in (1.0, -1.0):
        canvas.paint_section(Section(sign * (ring + 0.5 * body.transverse_mm), canal.cy + 0.2 * canal.a,
                                     0.5 * body.transverse_mm, 0.9 * arch), BONE, onto=inside)
    canvas.paint_section(canal, CSF, onto=(BONE,))
    ribs = 0
    cav = body.cavity()
    big_a, big_b = cav.a + 0.5 * body.wall_mm[1], cav.b + 0.5 * body.wall_mm[2]
    radius = body.width_mm * rng.uniform(0.01, 0.016)
    for level, reach in ((1.5, (0.5, 1.0)), (2.5, (0.9, 1.4))):          # the 12th and 11th rib
        z_origin = level * period
        for sign in (1.0, -1.0):
            sweep = rng.uniform(*reach)
            if z_origin - sweep * big_a * 0.6 > z1 + radius or z_origin < z0 - 40.0:
                continue
            phi0 = math.asin(min(0.95, (ring + body.transverse_mm) / big_a))
            phi = np.linspace(phi0, phi0 + sweep, 24)
            drop = rng.uniform(0.3, 0.6) * big_a * (phi - phi0)
            path = np.stack([sign * big_a * np.sin(phi), cav.cy - big_b * np.cos(phi), z_origin - drop], axis=1)
            canvas.paint(Tube(path, np.full(len(path), radius)), BONE, onto=inside)
            ribs += 1
    canvas.paint_section(body.aorta, BLOOD, onto=inside)
    canvas.paint_section(body.vena_cava, BLOOD, onto=inside)
    return ribs


def _paint_arms(canvas: Canvas, body: Body) -> None:
    for arm in body.arms:
        if arm is None:
            continue
        canvas.paint_section(arm.outline, SUBCUT, onto=(AIR,))
        canvas.paint_section(arm.outline.inset(arm.fat_mm, arm.fat_mm, arm.fat_mm), MUSCLE, onto=(SUBCUT,))
        canvas.paint_section(arm.bone, BONE, onto=(MUSCLE,))


def paint_abdomen(canvas: Canvas, body: Body, sites: dict[str, KidneySite], rng: np.random.Generator, *,
                  bowel_loops: tuple[int, int], gas_probability: float, gallbladder_probability: float,
                  stomach_fill: Intervals) -> dict[str, Any]:
    """Paint everything but the kidneys, in this order (later wins): soft tissue inside the
    outline, fat, colon and small bowel, stomach and duodenum, liver, gallbladder and spleen,
    muscles and body wall, spine, ribs and great vessels, arms.  `sites` ("right", "left") are
    the kidneys the organs are placed around.  Returns what was drawn (JSON-ready)."""
    canvas.paint_section(body.outline, SOFT)
    drawn: dict[str, Any] = {}
    drawn.update(_paint_fat_and_bowel(canvas, body, sites, rng, bowel_loops, gas_probability))
    drawn.update(_paint_upper_gut(canvas, body, sites, rng, stomach_fill, gas_probability))
    drawn.update(_paint_solid_organs(canvas, body, sites, rng, gallbladder_probability))
    _paint_muscles_and_wall(canvas, body, rng)
    drawn["ribs"] = _paint_spine(canvas, body, rng)
    _paint_arms(canvas, body)
    return drawn
