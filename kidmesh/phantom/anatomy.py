"""Anatomy of the synthetic MRU phantom: one patient's kidney as signed-distance shapes.

`draw_anatomy(seed, index, attempt)` draws one patient's kidney in the body frame (RAS axes,
mm): the collecting system (dilated renal pelvis, 2-4 major calyces branching into minor
calyces with cupped / blunted / clubbed ends by SFU grade, a narrowed UPJ, a curved proximal
ureter with a rounded end) for the pre-operative and the post-pyeloplasty stage, the kidney
parenchyma, and bright distractors (spinal canal, bowel loops, an optional renal cyst).  The
shapes are those of `kidmesh.phantom.shapes`; the hubmap family takes its layout from a
`kidmesh.phantom.reference_layouts.Template`.

Kidney-local frame used while drawing: u medial (towards the hilum), v anterior, w superior.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from kidmesh.phantom.curves import (bezier_curve, cosine_ramp, random_rotation, resample_polyline,
                                    rotation_about, unit)
from kidmesh.phantom.reference_layouts import Template
from kidmesh.phantom.shapes import (Ellipsoid, Grid, Shape, SmoothSubtract, SmoothUnion, Tube,
                                    ellipsoid_exit_distance, render, sphere)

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
OUTLET_BLEND_MM = 1.5                  # smooth-union width of the outlet with the pelvis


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
    rz = rotation_about(np.array([0, 0, 1.0]), s * hilum)
    rx = rotation_about(np.array([1.0, 0, 0]), tilt_ap)
    ry = rotation_about(np.array([0, 1.0, 0]), s * tilt_ml)
    return rz @ rx @ ry @ mirror


@dataclass(frozen=True)
class _KidneyDraw:
    """The drawn kidney in its local frame (centred at the origin; mm)."""

    length: float
    scale: float                  # length / 70 mm: parenchyma and calyx sizes are tabulated at 70 mm
    semi_axes: np.ndarray         # (3,) along u, v, w
    parenchyma_mm: float
    semi_apd: float               # half the pelvis APD of the grade
    inner: np.ndarray             # (3,) semi-axes of the sinus: the kidney less its parenchyma
    template: Template | None     # hubmap family: the reference scaled to this kidney, jittered
    template_scale: float | None


@dataclass(frozen=True)
class _PelvisDraw:
    """The renal pelvis ellipsoid of both stages (local frame, mm)."""

    center: np.ndarray
    axes: np.ndarray              # (3, 3) rows: principal axes
    semi_pre: np.ndarray          # (3,) semi-axes before the operation
    semi_post: np.ndarray         # (3,) after it (APD reduced)
    ap_axis: int                  # the principal axis whose diameter is the APD
    reduction: float              # post-pyeloplasty APD reduction (fraction)

    def semi(self, stage: str) -> np.ndarray:
        return self.semi_pre if stage == "pre" else self.semi_post


@dataclass(frozen=True)
class _CalyxTree:
    """Major and minor calyces (local frame, mm)."""

    tubes: list[tuple[np.ndarray, np.ndarray, float]]     # (points (K, 3), radii (K,), blend)
    cutters: list[tuple[np.ndarray, float, float]]        # papilla spheres: (centre, radius, blend)
    calyces: list[Calyx]
    n_major: int


@dataclass(frozen=True)
class _OutletDraw:
    """Funnel, UPJ neck and proximal ureter: one centreline for both stages (local frame, mm)."""

    points: np.ndarray                  # (K, 3) centreline from inside the pelvis to the ureter end
    radii: dict[str, np.ndarray]        # stage -> (K,) radius profile
    upj_center: np.ndarray              # middle of the neck
    upj_radius: dict[str, float]
    neck_length_mm: float
    ureter_radius_mm: float
    ureter_length_mm: float             # centreline length beyond the neck
    ureter_direction: np.ndarray        # unit, at the ureter end


def draw_anatomy(seed: int, index: int, attempt: int = 0, grade: int | None = None,
                 templates: dict[str, Template] | None = None) -> Anatomy:
    """Draw patient `index` of cohort `seed` (resample number `attempt`); `grade` fixes the SFU
    grade (1-4), otherwise it is drawn uniformly.  Pure parameters: no grids are evaluated.

    templates: {"left": Template, "right": Template} (`reference_layouts.load_hubmap_template`): the calyx
    layout, pelvis orientation and proximal ureter path come from the reference collecting
    system of the drawn side, scaled to the drawn kidney length and jittered; sizes (pelvis
    APD, calyx and UPJ widths, ureter) still follow the grade.

    Every step draws from the one stream in a fixed order (kidney, pelvis, calyces, outlet,
    distractors): the cohort is defined by that order."""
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
    kidney = _draw_kidney(rng, g, template)
    pelvis = _draw_pelvis(rng, kidney)
    tree = _draw_calyces(rng, g, kidney, pelvis)
    outlet = _draw_outlet(rng, kidney, pelvis)

    body_calyces = tuple(replace(c, end_center=_body(c.end_center, to_body), direction=c.direction @ to_body.T)
                         for c in tree.calyces)
    parameters: dict[str, Any] = {"kidney_semi_axes_mm": kidney.semi_axes.tolist(),
                                  "pelvis_apd_reduction": pelvis.reduction, "pelvis_ap_axis": pelvis.ap_axis,
                                  "upj_neck_length_mm": outlet.neck_length_mm,
                                  "family": "synthetic" if template is None else "hubmap"}
    if template is not None:
        parameters.update(template=template.source, template_scale=kidney.template_scale)
    anatomy = Anatomy(index=index, seed=seed, attempt=attempt, grade=g, side=side,
                      kidney_length_mm=float(kidney.length), kidney=_kidney_shape(kidney, pelvis, to_body),
                      parenchyma_mm=float(kidney.parenchyma_mm), stages=_stages(pelvis, tree, outlet, to_body),
                      calyces=body_calyces, n_major=tree.n_major, parameters=parameters)
    return replace(anatomy, distractors=_distractors(anatomy, rng))


def _body(points: np.ndarray, to_body: np.ndarray) -> np.ndarray:
    """Kidney-local points (..., 3) in the body frame."""
    return np.asarray(points) @ to_body.T


def _draw_kidney(rng: np.random.Generator, g: int, template: Template | None) -> _KidneyDraw:
    """Kidney size and parenchyma by grade (hydronephrosis enlarges the kidney a little); the
    hubmap family scales its reference so that the tips plus parenchyma have the drawn length."""
    length = rng.uniform(*KIDNEY_LENGTH_MM)
    scale = length / 70.0
    grow = 1.0 + 0.05 * (g - 1)
    semi_k = np.array([length * rng.uniform(0.22, 0.26) * grow,   # u: half width
                       length * rng.uniform(0.18, 0.21) * grow,   # v: half thickness
                       length / 2.0])                             # w: half length
    t_par = rng.uniform(*PARENCHYMA_MM[g]) * scale
    apd = rng.uniform(*APD_MM[g])
    tpl, t_scale = None, None
    if template is not None:
        t_scale = (length / 2.0 - t_par) / float(template.kidney_semi_axes(0.0)[2])
        tpl = template.scaled(t_scale, rng)
        semi_k = tpl.kidney_semi_axes(t_par)
    return _KidneyDraw(length, scale, semi_k, t_par, apd / 2.0, semi_k - t_par, tpl, t_scale)


def _draw_pelvis(rng: np.random.Generator, kidney: _KidneyDraw) -> _PelvisDraw:
    """The pre-operative pelvis (APD of the grade) and the post-operative one (APD reduced)."""
    semi_v, length, semi_k, tpl = kidney.semi_apd, kidney.length, kidney.semi_axes, kidney.template
    if tpl is None:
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
        gain = (ellipsoid_exit_distance(semi_p, pelvis_axes, medial)
                - ellipsoid_exit_distance(tpl.pelvis_semi, pelvis_axes, medial))
        c_p = tpl.pelvis_center + 0.8 * max(gain, 0.0) * medial
    ap_axis = 1 if tpl is None else tpl.pelvis_ap_axis
    reduction = rng.uniform(*APD_REDUCTION)
    shrink = np.full(3, 1 - 0.5 * reduction)
    shrink[ap_axis] = 1 - reduction
    return _PelvisDraw(c_p, pelvis_axes, semi_p, semi_p * shrink, ap_axis, reduction)


def _calyx_direction(theta_deg: float, phi_deg: float) -> np.ndarray:
    """Unit direction (local) at polar angle theta from superior, turned by phi towards anterior."""
    th, ph = np.deg2rad(theta_deg), np.deg2rad(phi_deg)
    return unit([-np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


def _inner_hit(inner: np.ndarray, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Where the ray origin + t d (origin inside) leaves the ellipsoid of semi-axes `inner`."""
    a = np.sum((d / inner) ** 2)
    b = 2 * np.sum(origin * d / inner ** 2)
    c = np.sum((origin / inner) ** 2) - 1.0
    return origin + d * (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)


def _draw_calyces(rng: np.random.Generator, g: int, kidney: _KidneyDraw, pelvis: _PelvisDraw) -> _CalyxTree:
    """2-4 major calyces fanned out from the sinus (or the reference's), each branching into
    minor calyces that reach the inner kidney surface."""
    semi_k, c_p, tpl = kidney.semi_axes, pelvis.center, kidney.template
    n_major = int(rng.choice([2, 3, 4], p=[0.25, 0.5, 0.25]))      # drawn in both families
    r_inf = rng.uniform(*INFUNDIBULUM_RADIUS_MM[g]) * min(1.0, 0.6 + 0.4 * kidney.scale)
    sinus = np.array([0.15 * semi_k[0], 0.0, 0.5 * c_p[2]])
    thetas = np.linspace(25.0, 155.0, n_major) + rng.uniform(-8.0, 8.0, n_major)
    if tpl is not None:
        n_major = len(tpl.branches)
    tree = _CalyxTree([], [], [], n_major)
    for j in range(n_major):
        # Branch point of major calyx j, then the ends of its minor calyces (local mm).
        if tpl is None:
            theta = thetas[j]
            tip_major = _inner_hit(kidney.inner, sinus, _calyx_direction(theta, rng.uniform(-10, 10)))
            branch = sinus + rng.uniform(0.45, 0.6) * (tip_major - sinus)
        else:
            branch = tpl.branches[j]
        tree.tubes.append(_major_calyx(rng, branch, pelvis, r_inf))
        if tpl is None:
            n_minor = int(rng.choice([2, 3], p=[0.5, 0.5])) if j in (0, n_major - 1) else 2
            phis = np.linspace(-30.0, 30.0, n_minor) + rng.uniform(-6.0, 6.0, n_minor)
            # A generator: each tip's angle is drawn just before that minor calyx's sizes.
            tips = (_inner_hit(kidney.inner, sinus, _calyx_direction(theta + rng.uniform(-12.0, 12.0), phi))
                    for phi in phis)
        else:
            tips = iter(tpl.tips[j])
        for tip in tips:
            _add_minor_calyx(rng, g, tree, j, branch, tip, r_inf)
    return tree


def _major_calyx(rng: np.random.Generator, branch: np.ndarray, pelvis: _PelvisDraw,
                 r_inf: float) -> tuple[np.ndarray, np.ndarray, float]:
    """The infundibulum from inside the post-operative pelvis to `branch`, gently bent:
    (points (K, 3), radii (K,), blend width)."""
    c_p = pelvis.center
    towards = unit(branch - c_p)
    start = c_p + 0.25 * ellipsoid_exit_distance(pelvis.semi_post, pelvis.axes, towards) * towards
    mid = 0.5 * (start + branch)
    bend = rng.normal(size=3)
    bend -= bend.dot(towards) * towards
    ctrl = mid + 0.12 * np.linalg.norm(branch - start) * unit(bend)
    pts, s = resample_polyline(bezier_curve(np.array([start, ctrl, branch])), STEP_MM)
    rad = cosine_ramp(s, 0.0, s[-1], r_inf, 0.9 * r_inf)
    return pts, rad, rng.uniform(1.5, 2.5)


def _add_minor_calyx(rng: np.random.Generator, g: int, tree: _CalyxTree, major: int, branch: np.ndarray,
                     tip: np.ndarray, r_inf: float) -> None:
    """One minor calyx from `branch` to `tip` with the grade's end (cupped / blunted: a papilla
    cut out of the end sphere; clubbed: the bare sphere), added to `tree`."""
    end_shape = CALYX_END[g]
    r_neck = 0.9 * r_inf * rng.uniform(0.75, 0.9)
    if end_shape == "cupped":
        r_end = r_neck * rng.uniform(1.3, 1.55)
    elif end_shape == "blunted":
        r_end = r_neck * rng.uniform(1.1, 1.25)
    else:
        r_end = r_neck * rng.uniform(1.45, 1.8)
    axis = unit(tip - branch)
    end_c = tip - axis * r_end
    length_m = float(np.linalg.norm(end_c - branch))
    flare = max((r_end - r_neck) / MAX_SLOPE, 1.0)
    pts, s = resample_polyline(np.array([branch, end_c]), STEP_MM)
    rad = cosine_ramp(s, 0.0, min(2.0, 0.3 * length_m), 0.9 * r_inf, r_neck)
    rad = np.where(s > length_m - flare, cosine_ramp(s, length_m - flare, length_m, r_neck, r_end), rad)
    if length_m < flare + 1.0 or np.any(np.abs(np.diff(rad)) >= np.diff(s)):
        # Too short a minor calyx for its flare: draw it as a plain end sphere.
        pts, rad = np.array([branch, end_c]), np.array([0.9 * r_inf, r_end])
        if abs(rad[1] - rad[0]) >= np.linalg.norm(end_c - branch):
            rad[1] = rad[0]
            r_end = rad[0]
    tree.tubes.append((pts, rad, 1.0))
    if end_shape == "cupped":
        rho = 0.75 * r_end
        depth = CUP_DEPTH[g] * r_end
        tree.cutters.append((end_c + axis * (r_end + rho - depth), rho, 0.3))
    elif end_shape == "blunted":
        rho = 3.0 * r_end
        tree.cutters.append((end_c + axis * (r_end + rho - 0.15 * r_end), rho, 0.5))
    tree.calyces.append(Calyx(major, end_c, axis, float(r_neck), float(r_end), end_shape))


def _draw_outlet(rng: np.random.Generator, kidney: _KidneyDraw, pelvis: _PelvisDraw) -> _OutletDraw:
    """UPJ and ureter: one centreline (pelvis -> neck -> curved or reference ureter) for both
    stages; the radius profiles differ (narrow UPJ before the operation, wide after)."""
    c_p, tpl = pelvis.center, kidney.template
    d_out = (unit([rng.uniform(0.3, 0.7), rng.uniform(-0.25, 0.25), -1.0]) if tpl is None
             else unit(tpl.upj - c_p))
    e_pre = ellipsoid_exit_distance(pelvis.semi_pre, pelvis.axes, d_out)
    e_post = ellipsoid_exit_distance(pelvis.semi_post, pelvis.axes, d_out)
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
    if tpl is None:
        down = unit([rng.uniform(0.05, 0.25), rng.uniform(-0.2, 0.1), -1.0])
        ureter_curve = bezier_curve(np.array([q1, q1 + 0.4 * l_ur * d_out,
                                              q1 + 0.4 * l_ur * d_out + 0.65 * l_ur * down]))
    else:     # the reference ureter below its UPJ, moved to the end of the neck, cut at l_ur
        path = tpl.ureter - tpl.ureter[0] + q1
        pts, s_path = resample_polyline(path, 0.25)
        ureter_curve = pts[s_path <= l_ur * 1.05]
    centre = np.vstack([np.linspace(p0, q1, 50)[:-1], ureter_curve])
    pts_out, s_out = resample_polyline(centre, STEP_MM)
    s_abs = s_out + s_start                      # arc length measured from the pelvis centre
    wobble = 1.0 + 0.05 * np.sin(2 * np.pi * s_abs / rng.uniform(8.0, 14.0) + rng.uniform(0, 2 * np.pi))
    neck_span = (s_start, s_neck0, s_neck1)
    radii = {"pre": _outlet_radii(s_abs, neck_span, e_pre, pelvis.semi_pre, r_upj_pre, r_ur, wobble),
             "post": _outlet_radii(s_abs, neck_span, e_post, pelvis.semi_post, r_upj_post, r_ur, wobble)}
    return _OutletDraw(points=pts_out, radii=radii, upj_center=c_p + 0.5 * (s_neck0 + s_neck1) * d_out,
                       upj_radius={"pre": r_upj_pre, "post": r_upj_post}, neck_length_mm=neck,
                       ureter_radius_mm=r_ur, ureter_length_mm=float(s_abs[-1] - s_neck1),
                       ureter_direction=unit(pts_out[-1] - pts_out[-2]))


def _outlet_radii(s_abs: np.ndarray, neck_span: tuple[float, float, float], e_pelvis: float,
                  semi: np.ndarray, r_upj: float, r_ur: float, wobble: np.ndarray) -> np.ndarray:
    """Radius (K,) along the outlet at arc lengths `s_abs` from the pelvis centre: a funnel
    narrowing to the UPJ at s_neck0 (no steeper than MAX_SLOPE), the neck up to s_neck1, a
    widening to the ureter over 4 mm, then the ureter with a slight wobble.
    neck_span: (s_start, s_neck0, s_neck1) mm; e_pelvis: the pelvis's reach along the outlet."""
    s_start, s_neck0, s_neck1 = neck_span
    r_funnel = max(0.6 * float(semi.min()), r_upj)
    ramp_start = min(0.8 * e_pelvis, s_neck0 - (r_funnel - r_upj) / MAX_SLOPE * 1.6)
    ramp_start = max(ramp_start, s_start)
    r_funnel = min(r_funnel, r_upj + MAX_SLOPE / 1.6 * (s_neck0 - ramp_start))
    r = cosine_ramp(s_abs, ramp_start, s_neck0, r_funnel, r_upj)
    r = np.where(s_abs > s_neck1, cosine_ramp(s_abs, s_neck1, s_neck1 + 4.0, r_upj, r_ur), r)
    return np.where(s_abs > s_neck1 + 4.0, r_ur * wobble, r)


def _stages(pelvis: _PelvisDraw, tree: _CalyxTree, outlet: _OutletDraw, to_body: np.ndarray) -> dict[str, Stage]:
    """Both stages in the body frame: pelvis, outlet and calyces smoothly joined, papillae cut."""
    body_tubes = [Tube(_body(pts, to_body), rad) for pts, rad, _ in tree.tubes]
    body_blends = [k for _, _, k in tree.tubes]
    body_cutters = [sphere(_body(c, to_body), r) for c, r, _ in tree.cutters]
    cutter_blends = tuple(k for _, _, k in tree.cutters)
    stages: dict[str, Stage] = {}
    for name in ("pre", "post"):
        pelvis_shape = Ellipsoid(_body(pelvis.center, to_body), pelvis.axes @ to_body.T, pelvis.semi(name))
        outlet_tube = Tube(_body(outlet.points, to_body), outlet.radii[name])
        union = SmoothUnion(tuple([pelvis_shape, outlet_tube] + body_tubes),
                            tuple([0.0, OUTLET_BLEND_MM] + body_blends))
        shape: Shape = SmoothSubtract(union, tuple(body_cutters), cutter_blends) if body_cutters else union
        stages[name] = Stage(name, shape, pelvis_shape, outlet_tube, _body(outlet.upj_center, to_body),
                             float(outlet.upj_radius[name]), _body(outlet.points[-1], to_body),
                             outlet.ureter_direction @ to_body.T, float(outlet.ureter_radius_mm),
                             outlet.ureter_length_mm)
    return stages


def _kidney_shape(kidney: _KidneyDraw, pelvis: _PelvisDraw, to_body: np.ndarray) -> Shape:
    """Kidney parenchyma (body frame): an ellipsoid with a smooth hilar notch on the medial side."""
    semi_k, c_p = kidney.semi_axes, pelvis.center
    local_axes = np.eye(3) if kidney.template is None else kidney.template.kidney_axes
    bean = Ellipsoid(np.zeros(3), local_axes @ to_body.T, semi_k)     # axes rows in the body frame
    notch = sphere(_body(np.array([semi_k[0] * 1.25, c_p[1], c_p[2]]), to_body), 0.55 * semi_k[0])
    return SmoothSubtract(bean, (notch,), (4.0,))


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
