"""Where the ureteropelvic junction (UPJ) is narrowed: the centerline path from the pelvis to the
ureter end, the lumen's radius along it, and the narrowest section below the pelvis.

Method: the curve skeleton of `cfd.end_detection.extract_centerline` gives the path from the
pelvis (the largest inscribed sphere) to the ureteral end (`detect_outlet`, or the tube end
nearest a landmark). The voxel path is resampled every `STEP_MM`, smoothed (Gaussian, sigma
`PATH_SMOOTHING_MM`) and its tangents taken. At every station `RAYS` rays in the plane normal to
the tangent measure the distances d(theta) to the wall; the section radius is the equivalent
radius sqrt(mean d^2) of the star polygon they span (exact for a convex section whatever the
station's offset from its centre, so it is sub-voxel), the inscribed radius their minimum. The
radius profile is median-filtered and smoothed over about a millimetre.

The narrowing: below the pelvis (stations outside its inscribed sphere, and more than
`TIP_MARGIN_MM` before the end of the path) and at the junction (within `UPJ_WINDOW_MM` of arc
beyond where the path leaves the pelvis body: the inscribed sphere and whatever joins it at least
`BODY_FRACTION` of its radius wide, as in `cfd.end_detection`), the station of least radius
r_min. A narrower section farther down is a ureteral narrowing, which a pyeloplasty does not
treat; it is named in the error when the junction itself is not narrowed. The ureter's
radius r_u is the median radius beyond the narrowed segment; the narrowed segment is the run of
stations around the minimum whose radius is below the midpoint (r_min + r_u) / 2; its centre is
the middle of the core where the radius is within a fifth of (r_u - r_min) of r_min. There is no
narrowing when r_min > (1 - NARROWING_TOLERANCE) r_u (a tube of even radius, a widened UPJ) or
when less than `MIN_URETER_BELOW_MM` of ureter lies beyond it (a tube that only tapers).
All coordinates and lengths are world millimetres.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from scipy import ndimage

from cfd.end_detection import (
    BODY_FRACTION,
    Centerline,
    assign_boundaries,
    check_landmarks,
    detect_outlet,
    extract_centerline,
)
from foundation.errors import ComputationError
from foundation.geometry import checked_surface_arrays

STEP_MM = 0.25                    # station spacing along the path
PATH_SMOOTHING_MM = 1.0           # Gaussian sigma on the voxel path (removes its staircase)
RADIUS_WINDOW_MM = 1.0            # median window of the radius profile
RAYS = 24                         # rays per section
TIP_MARGIN_MM = 1.0               # stations this close to the end of the path are not searched
NARROWING_TOLERANCE = 0.10        # a narrowing is at least 10 % narrower than the ureter below
MIN_URETER_BELOW_MM = 2.0         # ureter needed beyond the narrowing to measure its radius
UPJ_WINDOW_MM = 20.0              # the junction: this much arc beyond the pelvis body (an obstructing segment is 1-2 cm)
MAX_LANDMARK_DISTANCE_MM = 5.0    # an --outlet landmark farther from the surface is refused


@dataclass
class CenterlinePath:
    """Stations along the centerline from the pelvis (s = 0) to the ureter's end: `points` (k, 3)
    mm, unit `tangents` (k, 3) towards the ureter, arc length `s_mm` (k,), smoothed section radius
    `radius_mm` (k,) and inscribed radius `inscribed_mm` (k,) (nan where no section was found)."""

    points: np.ndarray
    tangents: np.ndarray
    s_mm: np.ndarray
    radius_mm: np.ndarray
    inscribed_mm: np.ndarray


@dataclass
class UPJNarrowing:
    """The narrowest section below the pelvis (see the module docstring); lengths in mm."""

    centre_mm: np.ndarray
    radius_mm: float
    inscribed_radius_mm: float
    length_mm: float
    s_centre_mm: float
    s_start_mm: float
    s_end_mm: float
    ureter_radius_mm: float
    pelvis_radius_mm: float
    pelvis_centre_mm: np.ndarray
    outlet_tip_mm: np.ndarray
    path: CenterlinePath
    centerline: Centerline
    s_body_exit_mm: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready summary (mm)."""
        def r(x: float) -> float:
            return round(float(x), 3)
        return {"centre_mm": [r(c) for c in self.centre_mm], "radius_mm": r(self.radius_mm),
                "inscribed_radius_mm": r(self.inscribed_radius_mm), "length_mm": r(self.length_mm),
                "arc_from_pelvis_mm": {"centre": r(self.s_centre_mm), "start": r(self.s_start_mm),
                                       "end": r(self.s_end_mm)},
                "ureter_radius_mm": r(self.ureter_radius_mm), "pelvis_radius_mm": r(self.pelvis_radius_mm),
                "pelvis_centre_mm": [r(c) for c in self.pelvis_centre_mm],
                "outlet_tip_mm": [r(c) for c in self.outlet_tip_mm],
                "pelvis_body_exit_arc_mm": r(self.s_body_exit_mm),
                "below_pelvis_body_mm": r(self.s_start_mm - self.s_body_exit_mm),
                "upj_window_mm": UPJ_WINDOW_MM, "narrowing_tolerance": NARROWING_TOLERANCE}


def _unit_normals(tangents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (k, 3) each, orthogonal to the unit `tangents` (k, 3) and to each other."""
    helper = np.where(np.abs(tangents[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(tangents, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    return e1, np.cross(tangents, e1)


def _plane_segments(vertices: np.ndarray, faces: np.ndarray, face_normals: np.ndarray, origin: np.ndarray,
                    normal: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The section of the surface by the plane through `origin` normal to `normal`: segment
    ends (n, 2, 3) mm and the outward normals (n, 3) of the faces they lie on."""
    height = (vertices - origin) @ normal
    height = np.where(height == 0.0, 1e-12, height)          # a vertex on the plane counts as above
    h = height[faces]                                          # (m, 3)
    crossing = (h.min(axis=1) < 0) & (h.max(axis=1) > 0)
    f, h = faces[crossing], h[crossing]
    a_idx, b_idx = f, np.roll(f, -1, axis=1)
    ha, hb = h, np.roll(h, -1, axis=1)
    cut = (ha < 0) != (hb < 0)                                # exactly two of the three edges
    w = ha / np.where(cut, ha - hb, 1.0)
    points = vertices[a_idx] + w[..., None] * (vertices[b_idx] - vertices[a_idx])
    order = np.argsort(~cut, axis=1, kind="stable")[:, :2]
    ends = np.take_along_axis(points, order[..., None], axis=1)
    return ends, face_normals[crossing]


def section_radii(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray,
                  tangents: np.ndarray, rays: int = RAYS) -> tuple[np.ndarray, np.ndarray]:
    """(equivalent radius (k,), inscribed radius (k,)) in mm of the lumen's sections through
    `points` (k, 3) mm normal to the unit `tangents` (k, 3), from `rays` in-plane rays each: the
    equivalent radius is sqrt(mean d^2) of the distances d to the first wall each ray meets, the
    inscribed their minimum. nan for a point outside the surface (a ray's first wall is met from
    outside) or with a ray that meets no wall."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    normals = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    e1s, e2s = _unit_normals(tangents)
    theta = 2.0 * np.pi * np.arange(rays) / rays
    u = np.column_stack([np.cos(theta), np.sin(theta)])                  # (rays, 2) in-plane
    equivalent, inscribed = np.full(len(points), np.nan), np.full(len(points), np.nan)
    for i, (p, t) in enumerate(zip(points, tangents)):   # one plane per station, vectorised over faces
        ends, seg_normals = _plane_segments(v, f, normals, p, t)
        if len(ends) == 0:
            continue
        basis = np.stack([e1s[i], e2s[i]])                                 # (2, 3)
        a = (ends[:, 0] - p) @ basis.T                                     # (n, 2)
        d = (ends[:, 1] - p) @ basis.T - a
        denom = u[:, None, 0] * d[None, :, 1] - u[:, None, 1] * d[None, :, 0]   # (rays, n)
        ok = np.abs(denom) > 1e-15
        denom = np.where(ok, denom, 1.0)
        dist = (a[None, :, 0] * d[None, :, 1] - a[None, :, 1] * d[None, :, 0]) / denom
        lam = (a[None, :, 0] * u[:, None, 1] - a[None, :, 1] * u[:, None, 0]) / denom
        dist = np.where(ok & (dist > 0) & (lam >= 0) & (lam <= 1), dist, np.inf)
        first = np.argmin(dist, axis=1)
        hit = dist[np.arange(rays), first]
        leaving = (seg_normals[first] @ basis.T * u).sum(axis=1) > 0       # met from inside
        if np.all(np.isfinite(hit)) and np.all(leaving):
            equivalent[i] = float(np.sqrt(np.mean(hit ** 2)))
            inscribed[i] = float(hit.min())
    return equivalent, inscribed


def _fill_nan(values: np.ndarray) -> np.ndarray:
    """Interior nan entries of a (k,) profile linearly interpolated from their neighbours."""
    ok = np.isfinite(values)
    if ok.all() or not ok.any():
        return values
    x = np.arange(len(values))
    return np.interp(x, x[ok], values[ok])


def centerline_path(vertices: np.ndarray, faces: np.ndarray, centerline: Centerline, end) -> CenterlinePath:
    """The stations (every STEP_MM, see the module docstring) from the pelvis to the tube end
    `end` (a `cfd.end_detection.TubeEnd`) with their section radii."""
    raw = end.points[::-1]                                    # the route runs tip -> pelvis
    arc = float(end.arc_mm.max()) - end.arc_mm[::-1]
    s = np.arange(0.0, arc[-1] + 1e-9, STEP_MM)
    pts = np.column_stack([np.interp(s, arc, raw[:, i]) for i in range(3)])
    pts = ndimage.gaussian_filter1d(pts, PATH_SMOOTHING_MM / STEP_MM, axis=0, mode="nearest")
    tangents = np.gradient(pts, axis=0)
    tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-12)
    radius, inscribed = section_radii(vertices, faces, pts, tangents)
    window = max(3, round(RADIUS_WINDOW_MM / STEP_MM) | 1)
    radius = ndimage.median_filter(_fill_nan(radius), size=window, mode="nearest")
    radius = ndimage.gaussian_filter1d(radius, 0.5 * RADIUS_WINDOW_MM / STEP_MM, mode="nearest")
    return CenterlinePath(points=pts, tangents=tangents, s_mm=s, radius_mm=radius, inscribed_mm=_fill_nan(inscribed))


def _ureter_end(vertices: np.ndarray, faces: np.ndarray, outlet_mm, source) -> tuple[Centerline, Any]:
    """The centerline and the ureteral tube end (detected, or nearest the `outlet_mm` landmark);
    ComputationError naming `source` when the surface has no ureter."""
    try:
        centerline = extract_centerline(vertices, faces)
        if outlet_mm is None:
            return centerline, detect_outlet(centerline)
        point = np.asarray(outlet_mm, dtype=float)
        check_landmarks(vertices, faces, {"outlet": point}, MAX_LANDMARK_DISTANCE_MM)
        return centerline, assign_boundaries(centerline, outlets=[point])[0].end
    except ComputationError as err:
        raise ComputationError("no ureter to operate on, so no ureteropelvic junction can be found: "
                               + err.problem, source) from None


def find_upj_narrowing(vertices: np.ndarray, faces: np.ndarray, outlet_mm=None,
                       source: str | Path | None = None) -> UPJNarrowing:
    """The UPJ narrowing of a closed, outward surface (vertices (n, 3) mm, faces (m, 3)) on the
    path from the pelvis to the ureter's end (`outlet_mm`: an optional (3,) world-mm landmark at
    that end). See the module docstring. ComputationError (naming `source`, the file) when the
    surface has no ureter or no narrowing clearly narrower than the ureter below it."""
    v, f = checked_surface_arrays(vertices, faces)
    centerline, end = _ureter_end(v, f, outlet_mm, source)
    path = centerline_path(v, f, centerline, end)
    s, radius = path.s_mm, path.radius_mm
    below = np.linalg.norm(path.points - centerline.pelvis_centre, axis=1) > centerline.pelvis_radius_mm
    below &= s <= s[-1] - TIP_MARGIN_MM
    below &= np.isfinite(radius)
    if below.sum() < 3:
        raise ComputationError("no ureter below the pelvis: the path from the pelvis to the outlet "
                               f"({s[-1]:.1f} mm) does not leave the pelvis' inscribed sphere "
                               f"(radius {centerline.pelvis_radius_mm:.1f} mm)", source)
    candidates = np.flatnonzero(below)
    pelvis_r = centerline.pelvis_radius_mm
    body = (np.linalg.norm(path.points - centerline.pelvis_centre, axis=1) < pelvis_r) | (radius >= BODY_FRACTION * pelvis_r)
    s_exit = float(s[int(np.argmax(~body))]) if (~body).any() else float(s[-1])
    junction = candidates[s[candidates] <= s_exit + UPJ_WINDOW_MM]
    if len(junction) == 0:
        junction = candidates[:1]
    i_min = int(junction[np.argmin(radius[junction])])
    r_min = float(radius[i_min])
    i_lowest = int(candidates[np.argmin(radius[candidates])])
    farther = (f"; the narrowest section below the pelvis, radius {radius[i_lowest]:.2f} mm at arc "
               f"{s[i_lowest]:.1f} mm, lies {s[i_lowest] - s_exit:.1f} mm below the pelvis body, past the "
               f"junction ({UPJ_WINDOW_MM:.0f} mm): a ureteral narrowing, which a pyeloplasty does not treat"
               if radius[i_lowest] < r_min and s[i_lowest] > s_exit + UPJ_WINDOW_MM else "")
    beyond = candidates[candidates > i_min]
    if len(beyond) * STEP_MM < MIN_URETER_BELOW_MM:
        raise ComputationError(f"no narrowing found: the path's radius is least ({r_min:.2f} mm) at the "
                               "end of the ureter, with no ureter below it to compare (the tube only "
                               "tapers); pass --outlet X,Y,Z at the ureter's end if another end was "
                               "taken for it", source)
    start, stop = _run_below(radius, i_min, 0.5 * (r_min + float(np.median(radius[beyond]))), candidates)
    distal = candidates[candidates > stop]
    r_u = float(np.median(radius[distal])) if len(distal) * STEP_MM >= MIN_URETER_BELOW_MM \
        else float(np.median(radius[beyond]))
    if r_min > (1.0 - NARROWING_TOLERANCE) * r_u:
        raise ComputationError(f"no narrowing found: the narrowest section at the ureteropelvic junction "
                               f"(radius {r_min:.2f} mm at arc {s[i_min]:.1f} mm from the pelvis) is not clearly "
                               f"narrower than the ureter below it (radius {r_u:.2f} mm); a narrowing "
                               f"must be at least {100 * NARROWING_TOLERANCE:.0f} % narrower" + farther, source)
    start, stop = _run_below(radius, i_min, 0.5 * (r_min + r_u), candidates)
    core_lo, core_hi = _run_below(radius, i_min, r_min + 0.2 * (r_u - r_min), candidates)
    i_centre = round(0.5 * (core_lo + core_hi))
    return UPJNarrowing(centre_mm=path.points[i_centre], radius_mm=r_min,
                        inscribed_radius_mm=float(np.nanmin(path.inscribed_mm[start:stop + 1])),
                        length_mm=float(s[stop] - s[start]) + STEP_MM, s_centre_mm=float(s[i_centre]),
                        s_start_mm=float(s[start]), s_end_mm=float(s[stop]), ureter_radius_mm=r_u,
                        pelvis_radius_mm=float(centerline.pelvis_radius_mm),
                        pelvis_centre_mm=np.asarray(centerline.pelvis_centre, dtype=float),
                        outlet_tip_mm=np.asarray(end.tip, dtype=float), path=path, centerline=centerline,
                        s_body_exit_mm=s_exit)


def _run_below(radius: np.ndarray, i: int, threshold: float, allowed: np.ndarray) -> tuple[int, int]:
    """(first, last) station index of the run around station `i` whose radius stays below
    `threshold`, within the `allowed` station indices (sorted)."""
    ok = np.zeros(len(radius), dtype=bool)
    ok[allowed] = radius[allowed] < threshold
    ok[i] = True
    lo, hi = i, i
    while lo > 0 and ok[lo - 1]:
        lo -= 1
    while hi < len(radius) - 1 and ok[hi + 1]:
        hi += 1
    return lo, hi
