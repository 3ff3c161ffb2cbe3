"""The two kidneys of a scene, placed beside the spine, and what surrounds them.

The target kidney and its collecting system are one patient of the phantom
(`kidmesh.phantom.cohort.accepted_anatomy`), unchanged except for what is drawn here: an
isotropic scale of system and kidney together (an SDF scaled by s on a grid scaled by s is
again an SDF), a shift of the kidney along its medial axis relative to the pelvis (intrarenal
pelvis: kidney moved medially; extrarenal: laterally, the pelvis out of the hilum), and, now and
then, a kink or a collapsed (narrow) segment of the proximal ureter (the same for both stages;
dropped when a stage's true surface would not stay one genus-0 component).  The contralateral
kidney is another phantom draw (grade by the settings, usually 1-2) mirrored to the other
side.  Body frame -> world: x = rotation @ (scale * x_body) + translation (`Placement`).

Around them: perirenal fat, bowel loops touching the kidney, renal sinus fat, renal arteries
and veins to the hila, a vessel crossing the target's UPJ, renal cysts beside or touching the
target system (never overlapping its lumen in either stage), the contralateral system.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from scipy import ndimage

from foundation.geometry import surface_topology
from kidmesh.phantom.anatomy import Anatomy, draw_anatomy
from kidmesh.phantom.cohort import STAGES, BodyTruth
from kidmesh.phantom.curves import bezier_curve, random_rotation, resample_polyline, rotation_about, unit
from kidmesh.phantom.shapes import (Ellipsoid, Grid, Shape, SmoothSubtract, SmoothUnion, Tube,
                                    ellipsoid_exit_distance, render, sphere)
from kidmesh.phantom.true_surface import field_on_grid, surface_from_field
from kidmesh.synth.labels import INDEX
from kidmesh.synth.organs import (BLOOD, LIVER, LOOSE, NOT_SKELETON, SPLEEN, VISCERAL, Body, Canvas, Intervals,
                                  KidneySite, draw_from, paint_bowel, scaled_shape, tube_along)

PARENCHYMA, PARENCHYMA_CONTRALATERAL = INDEX["parenchyma"], INDEX["parenchyma_contralateral"]
SINUS_FAT, CYST, URINE_CONTRALATERAL = INDEX["renal_sinus_fat"], INDEX["cyst"], INDEX["urine_contralateral"]
#: world kidney length (mm) the system scale is cut to: newborn to giant hydronephrosis
KIDNEY_LENGTH_MM = (35.0, 150.0)
CONTRALATERAL_LENGTH_MM = (40.0, 125.0)
URETER_SLOPE = 0.4          # |dr/ds| of the ramps into a collapsed ureter segment


@dataclass(frozen=True)
class Placement:
    """Body frame -> world mm: x = rotation @ (scale * x_body) + translation (rotation orthogonal)."""

    scale: float
    rotation: np.ndarray
    translation: np.ndarray

    def points(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, dtype=np.float64) * self.scale) @ self.rotation.T + self.translation

    def direction(self, d: np.ndarray) -> np.ndarray:
        return np.asarray(d, dtype=np.float64) @ self.rotation.T

    def shape(self, shape: Shape) -> Shape:
        return scaled_shape(shape, self.scale).transformed(self.rotation, self.translation)


@dataclass(frozen=True)
class Kidney:
    """One kidney in its body frame (mm) and its placement: parenchyma solid, renal sinus,
    collecting system per stage (the contralateral one has the same for both), the pelvis
    centre and the medial unit vector; the target also carries its exact truths per stage
    and its outlet tubes (for the crossing vessel)."""

    side: str
    parenchyma: Shape
    bean: Ellipsoid
    sinus: Ellipsoid
    systems: dict[str, Shape]
    pelvis_centre: np.ndarray
    medial: np.ndarray
    placement: Placement
    truths: dict[str, BodyTruth] | None = None
    outlets: dict[str, Tube] | None = None
    upj_centre: np.ndarray | None = None
    record: dict[str, Any] | None = None

    def world_extent(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (3,) world mm of kidney and both stages' systems relative to the kidney centre."""
        centred = replace(self.placement, translation=np.zeros(3))
        boxes = [centred.shape(s).bbox() for s in (self.parenchyma, *self.systems.values())]
        c = centred.points(self.bean.center)
        return np.min([b[0] for b in boxes], axis=0) - c, np.max([b[1] for b in boxes], axis=0) - c

    def centre(self) -> np.ndarray:
        return self.placement.points(self.bean.center)

    def site(self) -> KidneySite:
        lo, hi = self.world_extent()
        c = self.centre()
        return KidneySite(self.side, c, c + lo, c + hi, self.placement.points(self.pelvis_centre))


def _bean_and_medial(kidney: Shape, side: str) -> tuple[Ellipsoid, np.ndarray]:
    """The phantom kidney's ellipsoid and its medial unit vector (towards the hilar notch)."""
    if isinstance(kidney, SmoothSubtract) and isinstance(kidney.base, Ellipsoid) and kidney.cutters:
        return kidney.base, unit(kidney.cutters[0].center - kidney.base.center)
    if isinstance(kidney, Ellipsoid):
        return kidney, np.array([1.0 if side == "left" else -1.0, 0.0, 0.0])
    raise TypeError(f"unexpected phantom kidney shape {type(kidney).__name__}")


def _sinus(bean: Ellipsoid, parenchyma_mm: float, rng: np.random.Generator) -> Ellipsoid:
    inner = np.maximum(bean.radii - parenchyma_mm, 0.3 * bean.radii)
    return Ellipsoid(bean.center, bean.axes, inner * rng.uniform(0.75, 0.9))


def _arclength(points: np.ndarray) -> np.ndarray:
    return np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]


def _with_outlet(shape: Shape, old: Tube, new: Tube) -> Shape:
    """`shape` with the child `old` (by identity) replaced by `new`."""
    if shape is old:
        return new
    if isinstance(shape, SmoothSubtract):
        return replace(shape, base=_with_outlet(shape.base, old, new))
    if isinstance(shape, SmoothUnion):
        return replace(shape, children=tuple(_with_outlet(c, old, new) for c in shape.children))
    return shape


def _ureter_changes(anatomy: Anatomy, rng: np.random.Generator, kink_probability: float,
                    narrowing_probability: float, scale: float) -> tuple[dict[str, Tube], dict[str, Any]]:
    """Outlet tubes per stage (body frame) with a collapsed segment and / or a kink of the ureter
    (drawn once, applied to both stages), both where the ureter has its own radius (7 mm past the
    middle of the UPJ neck, 2 mm before its end), and the record of what was drawn (world mm:
    body mm x `scale`)."""
    stage = anatomy.stages["pre"]
    points = stage.outlet.points
    s = _arclength(points)
    s_upj = s[int(np.argmin(np.linalg.norm(points - stage.upj_center, axis=1)))]
    first, last = s_upj + 7.0, s[-1] - 2.0
    narrow, kink = rng.random() < narrowing_probability, rng.random() < kink_probability
    n_at, n_half, n_frac = rng.random(), rng.uniform(1.0, 3.0), rng.uniform(0.25, 0.5)
    k_at, k_deg, k_axis = rng.uniform(0.2, 0.8), rng.uniform(40.0, 80.0), rng.normal(size=3)
    outlets = {name: anatomy.stages[name].outlet for name in STAGES}
    record: dict[str, Any] = {"collapsed_segment": None, "kink": None}
    r_ureter = stage.ureter_radius_mm
    r_min = max(0.5, r_ureter * n_frac)
    ramp = max(1.05 * r_ureter - r_min, 0.0) / URETER_SLOPE + 0.5     # the ureter wobbles by 5 %
    lo, hi = first + n_half + ramp, last - n_half - ramp
    if narrow and hi > lo:
        mid = lo + n_at * (hi - lo)
        for name, tube in outlets.items():
            t = np.clip((np.abs(s - mid) - n_half) / ramp, 0.0, 1.0)
            radii = r_min + (tube.radii - r_min) * 0.5 * (1.0 - np.cos(np.pi * t))
            outlets[name] = Tube(tube.points, np.minimum(tube.radii, radii))
        record["collapsed_segment"] = {"at_mm_below_upj": round(scale * (mid - s_upj), 2),
                                       "length_mm": round(scale * 2 * n_half, 2),
                                       "diameter_mm": round(scale * 2 * r_min, 2)}
    if kink and last - first > 4.0:
        k = int(np.searchsorted(s, first + k_at * (last - first)))
        tangent = unit(points[k + 1] - points[k - 1])
        axis = np.cross(tangent, unit(k_axis))
        rot = rotation_about(axis if np.linalg.norm(axis) > 1e-6 else np.cross(tangent, [1.0, 0.0, 0.0]),
                             np.deg2rad(k_deg))
        for name, tube in outlets.items():
            bent = tube.points.copy()
            bent[k + 1:] = (bent[k + 1:] - bent[k]) @ rot.T + bent[k]
            outlets[name] = Tube(bent, tube.radii)
        record["kink"] = {"at_mm_below_upj": round(scale * (s[k] - s_upj), 2), "angle_deg": round(k_deg, 2)}
    return outlets, record


def _genus_zero_truths(shapes: dict[str, Shape], surface_mm: float, far_mm: float) -> dict[str, BodyTruth] | None:
    """Exact truths of every stage's shape, or None if one is not a single genus-0 component."""
    out = {}
    for name, shape in shapes.items():
        grid, values = field_on_grid(shape, surface_mm, far_mm)
        v, f = surface_from_field(grid, values)
        top = surface_topology(f, len(v))
        if not (top["euler"] == 2 and top["components"] == 1 and top["watertight"] and top["oriented"]):
            return None
        out[name] = BodyTruth(grid, values, v, f, top, far_mm)
    return out


def draw_target(anatomy: Anatomy, truths: dict[str, BodyTruth], rng: np.random.Generator, *, scales: Intervals,
                exposures: Intervals, kink_probability: float, narrowing_probability: float,
                surface_mm: float) -> Kidney:
    """The target kidney: scale (log-uniform over `scales`, cut so that the kidney's length stays
    within KIDNEY_LENGTH_MM), a small extra rotation, the pelvis exposure (kidney shift along its
    medial axis in units of the pelvis's medial reach, at most 0.6 parenchyma thicknesses
    medially and 1.5 laterally) and the ureter changes."""
    length = anatomy.kidney_length_mm
    log_scales = tuple((math.log(a), math.log(b)) for a, b in scales)
    scale = math.exp(draw_from(rng, log_scales, lo=math.log(KIDNEY_LENGTH_MM[0] / length),
                               hi=math.log(KIDNEY_LENGTH_MM[1] / length)))
    rotation = random_rotation(rng, 10.0)
    bean, medial = _bean_and_medial(anatomy.kidney, anatomy.side)
    pelvis = anatomy.stages["pre"].pelvis
    reach = ellipsoid_exit_distance(pelvis.radii, pelvis.axes, medial)
    exposure = draw_from(rng, exposures)
    t_par = anatomy.parenchyma_mm
    shift = float(np.clip(exposure * reach, -0.6 * t_par, 1.5 * t_par))
    move = -shift * medial                                   # positive shift: kidney lateral of the pelvis
    parenchyma = anatomy.kidney.transformed(np.eye(3), move)
    bean = bean.transformed(np.eye(3), move)
    outlets, ureter = _ureter_changes(anatomy, rng, kink_probability, narrowing_probability, scale)
    systems = {name: anatomy.stages[name].shape for name in STAGES}
    if ureter["collapsed_segment"] or ureter["kink"]:
        changed = {name: _with_outlet(systems[name], anatomy.stages[name].outlet, outlets[name]) for name in STAGES}
        new_truths = _genus_zero_truths(changed, surface_mm, truths["pre"].far)
        if new_truths is None:
            outlets = {name: anatomy.stages[name].outlet for name in STAGES}
            ureter = {"collapsed_segment": None, "kink": None, "rejected": True}
        else:
            systems, truths = changed, new_truths
    record = {"system_scale": round(scale, 4), "kidney_length_mm": round(length * scale, 2),
              "pelvis_exposure": round(shift / reach, 3), "kidney_shift_mm": round(shift * scale, 2),
              "pelvis": "intrarenal" if shift <= 0 else "extrarenal" if shift >= 0.3 * reach else "hilar",
              "ureter": ureter}
    return Kidney(anatomy.side, parenchyma, bean, _sinus(bean, t_par, rng), systems, pelvis.center, medial,
                  Placement(scale, rotation, np.zeros(3)), truths, outlets, anatomy.stages["pre"].upj_center, record)


def draw_contralateral(target: Kidney, rng: np.random.Generator, grades: tuple[int, ...], index: int) -> Kidney:
    """Another phantom draw (its own seed, a grade of `grades`) mirrored to the other side,
    about as long as the target kidney (x0.7-1.0, within CONTRALATERAL_LENGTH_MM)."""
    grade = int(rng.choice(grades))
    anatomy = draw_anatomy(int(rng.integers(0, 2 ** 31 - 1)), index, 0, grade=grade)
    side = "right" if target.side == "left" else "left"
    mirror = np.diag([-1.0, 1.0, 1.0]) if anatomy.side == target.side else np.eye(3)
    rotation = random_rotation(rng, 10.0) @ mirror
    target_length = target.record["kidney_length_mm"]
    length = float(np.clip(target_length * rng.uniform(0.7, 1.0), *CONTRALATERAL_LENGTH_MM))
    scale = length / anatomy.kidney_length_mm
    bean, medial = _bean_and_medial(anatomy.kidney, anatomy.side)
    system = anatomy.stages["pre"].shape
    return Kidney(side, anatomy.kidney, bean, _sinus(bean, anatomy.parenchyma_mm, rng), {"pre": system},
                  anatomy.stages["pre"].pelvis.center, medial, Placement(scale, rotation, np.zeros(3)),
                  record={"grade_sfu": grade, "kidney_length_mm": round(length, 2), "family": "synthetic"})


def place_kidneys(body: Body, kidneys: dict[str, Kidney], rng: np.random.Generator) -> dict[str, Kidney]:
    """Kidneys {"right", "left"} moved beside the spine: the medial edge 0.8-1.8 psoas radii past
    the vertebral body, the centre near the vertebral body's height (kept inside the cavity),
    the left kidney's centre 0.3 vertebrae below to 0.6 above the L1/L2 disc and the right
    one 0-1 vertebra lower."""
    cav, v = body.cavity(), body.vertebra
    period = body.vertebra_height_mm + body.disc_height_mm
    z_left = rng.uniform(-0.3, 0.6) * period
    z_centre = {"left": z_left, "right": z_left - rng.uniform(0.0, 1.0) * period}
    out = {}
    for side, kidney in kidneys.items():
        sign = 1.0 if side == "right" else -1.0
        lo, hi = kidney.world_extent()
        y = min(v.cy + rng.uniform(-0.5, 0.6) * v.b, cav.front() - 3.0 - hi[1])
        y = max(y, cav.back() + 3.0 - lo[1])
        medial, lateral = (-lo[0], hi[0]) if sign > 0 else (hi[0], -lo[0])
        x_med = v.a + body.psoas_mm * rng.uniform(0.8, 1.8)
        room = cav.half_width_at(y) - 3.0
        x_med = max(min(x_med, room - medial - lateral), 0.6 * v.a)
        centre = np.array([sign * (x_med + medial), y, z_centre[side]])
        p = kidney.placement
        translation = centre - p.rotation @ (p.scale * kidney.bean.center)
        out[side] = replace(kidney, placement=replace(p, translation=translation))
    return out


def _sdf_at(shape: Shape, point: np.ndarray, far: float) -> float:
    """The exact (clamped at far) SDF of `shape` at one point (mm)."""
    return float(render(shape, Grid(np.asarray(point, dtype=np.float64), np.ones(3), (1, 1, 1)), far)[0, 0, 0])


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    out = np.zeros_like(v)
    for j in range(3):
        np.add.at(out, f[:, j], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-12)


def _cyst_centres(kidney: Kidney, rng: np.random.Generator, count: tuple[int, int],
                  touching_probability: float) -> list[dict[str, Any]]:
    """Cysts of the target kidney (world centre, radius, touching): touching ones 0-0.8 mm off
    the system's surface inside the kidney, the others in the cortex at least 2 mm from it;
    each clear of the lumen of both stages (checked on the exact SDF, a distance bound)."""
    s = kidney.placement.scale
    truth = kidney.truths["pre"]
    normals = _vertex_normals(truth.vertices, truth.faces)
    q = (truth.vertices - kidney.bean.center) @ kidney.bean.axes.T / kidney.bean.radii
    candidates = np.flatnonzero(np.linalg.norm(q, axis=1) < 0.9)
    length = kidney.record["kidney_length_mm"]
    cysts = []
    for _ in range(int(rng.integers(count[0], count[1] + 1))):
        radius = rng.uniform(2.5, 10.0) * np.sqrt(length / 70.0)
        touching = bool(rng.random() < touching_probability) and len(candidates) > 0
        r_b = radius / s
        for _attempt in range(30):
            if touching:
                i = int(rng.choice(candidates))
                centre = truth.vertices[i] + normals[i] * (r_b + rng.uniform(0.0, 0.8) / s)
                need = r_b
            else:
                d = unit(rng.normal(size=3))
                centre = kidney.bean.center + d * ellipsoid_exit_distance(kidney.bean.radii, kidney.bean.axes, d) \
                    * rng.uniform(0.55, 0.95)
                need = r_b + 2.0 / s
            if all(_sdf_at(sh, centre, need + 1.0) >= need for sh in kidney.systems.values()):
                cysts.append({"centre_mm": kidney.placement.points(centre), "radius_mm": float(radius),
                              "touching_system": touching})
                break
    return cysts


def _renal_vessels(canvas: Canvas, body: Body, kidney: Kidney, rng: np.random.Generator) -> None:
    """Renal artery from the aorta (behind the vena cava on the right) and renal vein to the
    vena cava (in front of the aorta on the left), both ending in the hilum."""
    p = kidney.placement
    bean = p.shape(kidney.bean)
    medial = p.direction(kidney.medial)
    lip = bean.center + medial * 0.85 * ellipsoid_exit_distance(bean.radii, bean.axes, medial)
    hilum = p.points(kidney.pelvis_centre)
    sign = 1.0 if kidney.side == "right" else -1.0
    ao, vc = body.aorta, body.vena_cava
    r_a, r_v = ao.a * rng.uniform(0.3, 0.45), vc.a * rng.uniform(0.3, 0.45)
    z = hilum[2] + rng.uniform(-5.0, 8.0)
    end = 0.5 * (lip + hilum)
    start_a = np.array([ao.cx + sign * 0.8 * ao.a, ao.cy, z])
    via_a = (np.array([vc.cx, vc.back() - r_a - 1.0, z]) if sign > 0 else 0.5 * (start_a + lip))
    start_v = np.array([vc.cx, vc.cy, z - rng.uniform(0.0, 8.0)])
    via_v = (np.array([ao.cx, ao.front() + r_v + 1.0, start_v[2]]) if sign < 0 else 0.5 * (start_v + lip))
    # The vein ends in front of the artery (anterior = +y).
    for start, via, r, shift in ((start_a, via_a, r_a, -0.5 * r_a), (start_v, via_v, r_v, r_v + 1.0)):
        path = np.array([start, via, lip, end + np.array([0.0, shift, 0.0])])
        canvas.paint(tube_along(path, r), BLOOD, onto=NOT_SKELETON)


def _crossing_vessel(canvas: Canvas, kidney: Kidney, rng: np.random.Generator) -> dict[str, Any]:
    """A vessel passing the target's UPJ, anterior (70 %) or posterior, 0-0.8 mm off its wall."""
    p = kidney.placement
    points = kidney.outlets["pre"].points
    i = int(np.clip(np.argmin(np.linalg.norm(points - kidney.upj_centre, axis=1)), 1, len(points) - 2))
    s = _arclength(points)
    near = np.abs(s - s[i]) <= 4.0
    r_local = p.scale * max(float(t.radii[near].max()) for t in kidney.outlets.values())
    tangent = unit(p.direction(points[i + 1] - points[i - 1]))
    side = 1.0 if rng.random() < 0.7 else -1.0
    normal = unit(side * (np.array([0.0, 1.0, 0.0]) - tangent[1] * tangent))
    radius = rng.uniform(1.0, 2.5)
    gap = rng.uniform(0.0, 0.8)
    c = p.points(points[i]) + normal * (r_local + radius + gap)
    along = unit(np.cross(tangent, normal) + rng.uniform(-0.3, 0.3) * tangent)
    p0, p2 = c - along * rng.uniform(25.0, 50.0), c + along * rng.uniform(25.0, 50.0)
    path, _ = resample_polyline(bezier_curve(np.array([p0, 2 * c - 0.5 * (p0 + p2), p2])), 1.0)
    canvas.paint(Tube(path, np.full(len(path), radius)), BLOOD, onto=NOT_SKELETON)
    return {"side": "anterior" if side > 0 else "posterior", "diameter_mm": round(2 * radius, 2),
            "gap_mm": round(gap, 2)}


def _centroid(grid: Grid, parts: list[tuple[tuple[slice, ...], np.ndarray]]) -> np.ndarray:
    """World centroid (3,) mm of the union of masks given on index boxes of `grid`."""
    starts = np.min([[b.start for b in box] for box, _ in parts], axis=0)
    stops = np.max([[b.stop for b in box] for box, _ in parts], axis=0)
    union = np.zeros(tuple(stops - starts), dtype=bool)
    for box, mask in parts:
        union[tuple(slice(b.start - a, b.stop - a) for b, a in zip(box, starts))] |= mask
    idx = np.argwhere(union)
    return grid.origin + (idx.mean(axis=0) + starts) * grid.spacing


def paint_kidneys(canvas: Canvas, body: Body, kidneys: dict[str, Kidney], target_side: str,
                  target_system: tuple[tuple[slice, ...], np.ndarray], rng: np.random.Generator, *,
                  cysts: tuple[int, int], cyst_touching_probability: float, crossing_vessel_probability: float,
                  touching_bowel_probability: float, gas_probability: float) -> dict[str, Any]:
    """Paint both kidneys and their surroundings (perirenal fat, touching bowel, parenchyma,
    sinus fat, renal vessels, crossing vessel, cysts, contralateral system); the target's urine
    is painted afterwards by the caller.  `target_system` is the (box, inside mask) of the
    target system on the canvas.  Returns the record with both kidney centroids."""
    record: dict[str, Any] = {"perirenal_fat_mm": {}, "touching_bowel": {}}
    w = body.width_mm
    for side, kidney in kidneys.items():
        p = kidney.placement
        margin = rng.uniform(2.0, 5.0) + 0.4 * body.fat_mm[1]
        bean = p.shape(kidney.bean)
        canvas.paint(Ellipsoid(bean.center, bean.axes, bean.radii + margin), VISCERAL, onto=LOOSE + (LIVER, SPLEEN))
        canvas.paint(sphere(p.points(kidney.pelvis_centre), 0.4 * float(bean.radii.min()) + margin), VISCERAL,
                     onto=LOOSE + (LIVER, SPLEEN))
        record["perirenal_fat_mm"][side] = round(margin, 2)
        loops = 0
        if rng.random() < touching_bowel_probability:
            for _ in range(int(rng.integers(1, 3))):
                lateral = 1.0 if side == "right" else -1.0
                u = unit([lateral * rng.uniform(0.2, 0.8), 1.0, rng.uniform(-0.5, 0.5)])
                r = w * rng.uniform(0.015, 0.03)
                c = bean.center + u * (ellipsoid_exit_distance(bean.radii, bean.axes, u) + r + rng.uniform(-1.0, 1.5))
                along = unit(np.cross(u, unit(rng.normal(size=3))))
                t = np.linspace(-0.5, 0.5, 40)[:, None] * w * rng.uniform(0.15, 0.35)
                path = c + t * along + u * (t ** 2) / rng.uniform(30.0, 80.0)
                paint_bowel(canvas, rng, Tube(path, np.full(len(path), r)), r, gas_probability)
                loops += 1
        record["touching_bowel"][side] = loops
    masks = {}
    for side, kidney in kidneys.items():
        p = kidney.placement
        label = PARENCHYMA if side == target_side else PARENCHYMA_CONTRALATERAL
        masks[side] = [canvas.paint(p.shape(kidney.parenchyma), label, onto=NOT_SKELETON)]
        canvas.paint(p.shape(kidney.sinus), SINUS_FAT if side == target_side else VISCERAL, onto=(label,))
        _renal_vessels(canvas, body, kidney, rng)
    target = kidneys[target_side]
    record["crossing_vessel"] = (_crossing_vessel(canvas, target, rng) if rng.random() < crossing_vessel_probability
                                 else None)
    found = _cyst_centres(target, rng, cysts, cyst_touching_probability)
    for cyst in found:
        canvas.paint(sphere(cyst["centre_mm"], cyst["radius_mm"]), CYST, onto=NOT_SKELETON)
    record["cysts"] = [{"centre_mm": [round(float(x), 2) for x in c["centre_mm"]],
                        "radius_mm": round(c["radius_mm"], 2), "touching_system": c["touching_system"]}
                       for c in found]
    for side, kidney in kidneys.items():
        if side != target_side:
            hit = canvas.paint(kidney.placement.shape(kidney.systems["pre"]), URINE_CONTRALATERAL, onto=NOT_SKELETON)
            if hit is not None:
                masks[side].append(hit)
    masks[target_side].append(target_system)
    record["kidney_centres_mm"] = {("target" if side == target_side else "contralateral"):
                                   _centroid(canvas.grid, [m for m in parts if m is not None])
                                   for side, parts in masks.items()}
    return record


def urine_fraction(grid: Grid, kidney: Kidney, stage: str) -> np.ndarray:
    """Partial-volume fraction (float32, grid shape) of the target system of `stage`:
    clip(0.5 - d / spacing, 0, 1) of its exact SDF d (world mm), trilinear from the truth grid."""
    truth, p = kidney.truths[stage], kidney.placement
    h = float(grid.spacing[0])
    out = np.zeros(grid.shape, dtype=np.float32)
    verts = p.points(truth.vertices)
    box = grid.index_box(verts.min(axis=0) - h, verts.max(axis=0) + h)
    if box is None:
        return out
    start = grid.origin + grid.spacing * np.array([b.start for b in box])
    g = truth.grid
    matrix = (p.rotation.T * (h / p.scale)) / g.spacing[:, None]
    offset = (p.rotation.T @ (start - p.translation) / p.scale - g.origin) / g.spacing
    d = ndimage.affine_transform(truth.values, matrix, offset=offset, output_shape=tuple(b.stop - b.start for b in box),
                                 order=1, mode="constant", cval=truth.far, output=np.float32)
    out[box] = np.clip(0.5 - d * np.float32(p.scale / h), 0.0, 1.0)
    return out
