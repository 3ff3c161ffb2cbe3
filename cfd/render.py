"""Off-screen renderings of a flow result for the report, returned as PNG bytes.

Everything renders without a display: VTK picks EGL or OSMesa when no X server exists
(`pyvista.OFF_SCREEN = True`). Pre- and post-operative images of one quantity are made
comparable by a shared `View` (same view direction, up vector and scale in mm per pixel,
each centred on its own geometry) and a shared colour range computed from both stages.

The default view is anterior (coronal): the camera looks from the patient's front (+y in RAS)
towards the back with superior (+z) up, so the patient's right is on the image's left, as
clinicians read MR urography.

Cross-sections (the paper's Fig. 8 small / medium / large planes) are chosen by
`choose_sections`: candidate planes follow the flow from the inlets to the outlet, each fitted
to an isobar of the computed pressure (centroid and mean normal of the isosurface; viscous flow
crosses isobars at right angles, so the planes stay perpendicular to a bent ureter or a UPJ on
the side of the pelvis); without a pressure field, planes normal to the straight axis from the
centroid of the collecting system to the outlet. In each plane the connected section nearest
the plane's origin is kept, and a candidate that carries less than half the largest flux of
all candidates is dropped (a plane along a tube cuts a long strip of large area and no flow).
'large' is the largest section, 'small' the narrowest section
between it and the outlet (the UPJ), 'medium' the section between them whose area is closest
to the geometric mean of the two.
"""
from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pyvista as pv
from PIL import Image
from scipy.spatial import cKDTree

from cfd.fem.elements import p2_basis
from cfd.results_io import VTK_QUADRATIC_TETRA_ORDER

DEFAULT_SIZE = (600, 450)
ANTERIOR = ((0.0, -1.0, 0.0), (0.0, 0.0, 1.0))  # (view direction, up): look from +y towards -y
# Geometry overview: from anterior, 30 degrees above and 20 degrees from the patient's left, so
# that the caps and the section planes (often edge-on in a coronal view) are seen obliquely.
OBLIQUE = ((math.sin(math.radians(20)) * math.cos(math.radians(30)),
            -math.cos(math.radians(20)) * math.cos(math.radians(30)), -math.sin(math.radians(30))),
           (0.0, 0.0, 1.0))
ROLE_COLOURS = {"inlet": "#1f6fd1", "outlet": "#19a34a", "wall": "#d9cbb8"}
# a candidate section must carry at least this share of the largest flux of any candidate, and
# the flow must cross it: |integral of u.n| / integral of |u| at least CROSSING_RATIO_MIN (1 for
# flow normal to the plane; a plane running along a tube, which can cut the pelvis too, scores
# about 0.2 on the demo patient, every true cross-section 0.64 or more)
CROSSING_FLUX_FRACTION = 0.5
CROSSING_RATIO_MIN = 0.5
SECTION_COLOURS = {"small": "#1b2a8a", "medium": "#8a4b1b", "large": "#7a1fa2"}  # as the paper's Fig. 8


def _pv():
    pv.OFF_SCREEN = True      # render without a display (EGL or OSMesa)
    return pv


@dataclass(frozen=True)
class View:
    """Camera shared between stages: direction and up (unit vectors), parallel scale (mm:
    half the visible height)."""

    direction: tuple[float, float, float]
    up: tuple[float, float, float]
    parallel_scale: float


@dataclass(frozen=True)
class Section:
    """A cross-section plane: label, origin and unit normal (mm), area (mm^2) of the kept
    connected section, its centroid (mm) and radius of the disc of equal area (mm)."""

    label: str
    origin: tuple[float, float, float]
    normal: tuple[float, float, float]
    area_mm2: float
    centroid: tuple[float, float, float]
    equivalent_radius_mm: float


def _unit(v: Sequence[float]) -> np.ndarray:
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v)
    if n == 0:
        raise ValueError("zero vector")
    return v / n


def _screen_axes(direction: Sequence[float], up: Sequence[float]) -> tuple[np.ndarray, np.ndarray]:
    d = _unit(direction)
    u = np.asarray(up, dtype=float) - np.dot(up, d) * d
    if np.linalg.norm(u) < 1e-9:  # up parallel to the view: pick any perpendicular
        u = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
    u = _unit(u)
    return np.cross(d, u), u


def common_view(point_sets: Sequence[np.ndarray], direction: Sequence[float] = ANTERIOR[0],
                up: Sequence[float] = ANTERIOR[1], size: tuple[int, int] = DEFAULT_SIZE,
                margin: float = 1.08) -> View:
    """A view in which every point set (N_i, 3) mm, each centred on itself, fits the image."""
    right, upv = _screen_axes(direction, up)
    aspect = size[0] / size[1]
    half = 0.0
    for pts in point_sets:
        pts = np.asarray(pts, dtype=float)
        c = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        half_w = np.abs((pts - c) @ right).max()
        half_h = np.abs((pts - c) @ upv).max()
        half = max(half, half_h, half_w / aspect)
    return View(tuple(_unit(direction)), tuple(upv), float(half * margin))


def _plotter(size: tuple[int, int], shape: tuple[int, int] = (1, 1)):
    pv = _pv()
    pl = pv.Plotter(off_screen=True, window_size=list(size), shape=shape, border=False,
                    theme=pv.themes.DocumentTheme())
    pl.set_background("white")
    return pl


def _place_camera(pl, centre: Sequence[float], view: View) -> None:
    centre = np.asarray(centre, dtype=float)
    d = np.asarray(view.direction)
    pl.camera.focal_point = tuple(centre)
    pl.camera.position = tuple(centre - d * view.parallel_scale * 20.0)
    pl.camera.up = view.up
    pl.camera.parallel_projection = True
    pl.camera.parallel_scale = view.parallel_scale
    pl.reset_camera_clipping_range()


def _png(pl) -> bytes:
    pl.render()
    image = pl.screenshot(return_img=True)
    pl.close()
    buf = io.BytesIO()
    Image.fromarray(np.asarray(image)).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()


def _bar(title: str, fmt: str = "%.3g", **extra) -> dict:
    return dict(title=title, fmt=fmt, color="black", vertical=True, position_x=0.84, position_y=0.08,
                width=0.08, height=0.72, title_font_size=14, label_font_size=12, n_labels=5, **extra)


def _centre(points: np.ndarray) -> np.ndarray:
    return 0.5 * (points.min(axis=0) + points.max(axis=0))


def _text(pl, text: str) -> None:
    pl.add_text(text, position="upper_left", font_size=10, color="black")


def positive_range(values_list: Sequence[np.ndarray], decades: float = 3.0, upper_percentile: float = 99.0
                   ) -> tuple[float, float]:
    """(lo, hi) for a log colour scale shared by several arrays: hi the largest `upper_percentile`
    of them, lo the smallest positive 1st percentile but at most `decades` below hi."""
    finite = [np.asarray(v, dtype=float)[np.isfinite(v)] for v in values_list]
    finite = [v for v in finite if v.size]
    if not finite:
        return 1e-12, 1.0
    hi = max(float(np.percentile(v, upper_percentile)) for v in finite)
    pos = [v[v > 0] for v in finite]
    lo_candidates = [float(np.percentile(v, 1.0)) for v in pos if v.size]
    if hi <= 0:
        return 1e-12, 1.0
    lo = max(min(lo_candidates) if lo_candidates else hi * 10 ** -decades, hi * 10 ** -decades)
    return (lo, hi) if lo < hi else (hi / 10.0, hi)


def linear_range(values_list: Sequence[np.ndarray]) -> tuple[float, float]:
    """(min, max) over several arrays; widened when constant so a colour bar can be drawn."""
    finite = [np.asarray(v, dtype=float)[np.isfinite(v)] for v in values_list]
    finite = [v for v in finite if v.size]
    if not finite:
        return 0.0, 1.0
    lo, hi = min(float(v.min()) for v in finite), max(float(v.max()) for v in finite)
    if hi - lo <= 1e-12 * max(abs(hi), abs(lo), 1e-300):
        pad = max(abs(hi), 1.0) * 1e-3
        return lo - pad, hi + pad
    return lo, hi


# ----------------------------------------------------------------------------- renderings

def render_geometry(surface, caps: Mapping[str, tuple[str, object]], view: View,
                    sections: Sequence[Section] = (), title: str = "",
                    size: tuple[int, int] = DEFAULT_SIZE) -> bytes:
    """The reconstructed surface (pyvista PolyData, mm) with the caps coloured by role
    (caps: name -> (role, PolyData)) and the outlines of the cross-section planes."""
    pv = _pv()
    pl = _plotter(size)
    pl.add_mesh(surface, color=ROLE_COLOURS["wall"], opacity=0.35 if sections else 1.0,
                smooth_shading=True, specular=0.2)
    for name, (role, cap) in caps.items():
        if role in ("inlet", "outlet") and cap.n_points:
            pl.add_mesh(cap, color=ROLE_COLOURS[role], label=f"{role}: {name}")
    for sec in sections:
        disc = pv.Disc(center=sec.centroid, inner=0.0, outer=sec.equivalent_radius_mm * 1.05,
                       normal=sec.normal, c_res=48)
        pl.add_mesh(disc, color=SECTION_COLOURS.get(sec.label, "black"), opacity=0.85,
                    label=f"section: {sec.label}")
    if caps or sections:
        pl.add_legend(bcolor="white", face="rectangle", size=(0.26, 0.045 * (len(caps) + len(sections))),
                      loc="lower right", font_family="arial")
    _text(pl, title)
    _place_camera(pl, _centre(np.asarray(surface.points)), view)
    return _png(pl)


def render_wall_scalar(wall, name: str, clim: tuple[float, float], view: View, title: str,
                       bar_title: str, cmap: str = "viridis", log_scale: bool = False,
                       size: tuple[int, int] = DEFAULT_SIZE) -> bytes:
    """A point array `name` of the wall surface coloured in the shared range `clim`."""
    if name not in wall.point_data:
        raise KeyError(name)
    pl = _plotter(size)
    pl.add_mesh(wall, scalars=name, clim=clim, cmap=cmap, log_scale=log_scale, smooth_shading=True,
                scalar_bar_args=_bar(bar_title, "%.2g" if log_scale else "%.3g"))
    _text(pl, title)
    _place_camera(pl, _centre(np.asarray(wall.points)), view)
    return _png(pl)


def inlet_seeds(caps: Mapping[str, tuple[str, object]], faces: Sequence[Mapping], n_per_inlet: int = 40,
                seed: int = 0, volume=None, min_speed_fraction: float = 0.2) -> np.ndarray:
    """(n, 3) mm seed points just inside every inlet: triangle centroids of the inlet cap
    (a seeded subset), moved by 2 % of the cap radius against its outward normal. Without the
    cap triangles, points on rings of a disc of 0.8 cap radius from faces.json. With `volume`,
    seeds slower than `min_speed_fraction` of the fastest seed of their inlet are dropped: they
    sit at the rim, where a streamline of the interpolated field leaves through the wall."""
    rng = np.random.default_rng(seed)
    out = []
    for face in faces:
        if face.get("role") != "inlet":
            continue
        normal = _unit(face["normal"])
        radius = float(face.get("radius_mm") or 1.0)
        cap = caps.get(face["name"], (None, None))[1]
        if cap is not None and cap.n_cells:
            pts = np.asarray(cap.cell_centers().points)
            if len(pts) > n_per_inlet:
                pts = pts[rng.choice(len(pts), n_per_inlet, replace=False)]
        else:
            right, upv = _screen_axes(normal, [0.0, 0.0, 1.0])
            rings = [(0.0, 1)] + [(0.8 * k / 3, 6 * k) for k in (1, 2, 3)]
            pts = np.array([np.asarray(face["centroid"]) + r * (math.cos(t) * right + math.sin(t) * upv)
                            for r, n in rings for t in np.linspace(0, 2 * math.pi, n, endpoint=False)])
        pts = pts - 0.02 * radius * normal
        if volume is not None and len(pts):
            probe = _pv().PolyData(pts).sample(volume)
            speed = np.linalg.norm(np.asarray(probe.point_data["Velocity"]), axis=1)
            pts = pts[speed >= min_speed_fraction * speed.max()] if speed.max() > 0 else pts
        out.append(pts)
    return np.concatenate(out) if out else np.zeros((0, 3))


def trace_streamlines(volume, seeds: np.ndarray):
    """Streamlines (PolyData lines, mm) integrated forward from `seeds` (n, 3) mm through the
    P1 `Velocity` point field of `volume`; step lengths in cell lengths, so the speed scale
    (m/s versus mm) does not matter. Lines stop at the boundary (the outlet) or after 6 diagonals."""
    pv = _pv()
    diag = float(np.linalg.norm(np.ptp(np.asarray(volume.points), axis=0)))
    return volume.streamlines_from_source(
        pv.PolyData(np.asarray(seeds, dtype=float)), vectors="Velocity", integration_direction="forward",
        initial_step_length=0.3, max_step_length=0.5, max_steps=6000, max_length=6.0 * diag,
        terminal_speed=0.0, compute_vorticity=False)


def render_streamlines(volume, wall, seeds: np.ndarray, clim: tuple[float, float], view: View, title: str,
                       size: tuple[int, int] = DEFAULT_SIZE) -> bytes:
    """Streamlines from `seeds` (see `trace_streamlines`), coloured by speed on a log scale,
    inside the translucent wall."""
    lines = trace_streamlines(volume, seeds)
    pl = _plotter(size)
    pl.add_mesh(wall, color="#c8c8c8", opacity=0.18, smooth_shading=True)
    if lines.n_points:
        lines.point_data["speed"] = np.linalg.norm(np.asarray(lines.point_data["Velocity"]), axis=1)
        pl.add_mesh(lines, scalars="speed", clim=clim, cmap="viridis", log_scale=True, line_width=2,
                    scalar_bar_args=_bar("speed (m/s)", "%.2g"))
    _text(pl, title + ("" if lines.n_points else " (no streamline could be traced)"))
    _place_camera(pl, _centre(np.asarray(wall.points)), view)
    return _png(pl)


# ----------------------------------------------------------------------------- cross-sections

def _keep_nearest_region(section, point: np.ndarray):
    regions = section.connectivity(extraction_mode="all")
    ids = np.asarray(regions.cell_data["RegionId"])
    centres = np.asarray(regions.cell_centers().points)
    nearest = ids[np.argmin(np.linalg.norm(centres - point, axis=1))]
    return regions.extract_cells(np.flatnonzero(ids == nearest)).extract_surface(algorithm="dataset_surface")


def _section_flow(region, normal: np.ndarray) -> tuple[float, float] | None:
    """(volume flux (velocity units x mm^2) through a plane section along `normal`, crossing
    ratio |flux| / integral of |u| in [0, 1]); None without a `Velocity` point field."""
    if "Velocity" not in region.point_data:
        return None
    cells = region.point_data_to_cell_data(pass_point_data=False)
    u = np.asarray(cells.cell_data["Velocity"], dtype=float)
    area = np.asarray(region.compute_cell_sizes(length=False, area=True, volume=False).cell_data["Area"])
    flux = float(((u @ normal) * area).sum())
    speed = float((np.linalg.norm(u, axis=1) * area).sum())
    return flux, (abs(flux) / speed if speed > 0 else 0.0)


def _section_flux(region, normal: np.ndarray) -> float | None:
    """Volume flux (velocity units x mm^2) through a plane section along `normal`; None
    without a `Velocity` point field."""
    flow = _section_flow(region, normal)
    return None if flow is None else flow[0]


def _volume_centroid(volume) -> np.ndarray:
    sizes = volume.compute_cell_sizes(length=False, area=False, volume=True)
    vol = np.abs(np.asarray(sizes.cell_data["Volume"]))
    return (np.asarray(volume.cell_centers().points) * vol[:, None]).sum(axis=0) / vol.sum()


def slice_region(volume, origin: Sequence[float], normal: Sequence[float]):
    """The connected piece of the plane section of `volume` nearest to `origin` (PolyData)
    carrying the interpolated point data, or None when the plane misses the volume."""
    section = volume.slice(normal=tuple(normal), origin=tuple(origin))
    if section.n_cells == 0:
        return None
    return _keep_nearest_region(section, np.asarray(origin, dtype=float))


def _axis_candidates(volume, outlet_centroid: np.ndarray, outlet_radius_mm: float, n: int) -> list[tuple]:
    """Planes normal to the straight axis from the volume centroid to the outlet, upstream first."""
    centroid = _volume_centroid(volume)
    axis_vec = outlet_centroid - centroid
    if np.linalg.norm(axis_vec) < 1e-9:
        raise ValueError("the outlet lies at the centroid of the volume: no pelvis-to-outlet axis")
    axis = _unit(axis_vec)
    s_min = float(((np.asarray(volume.points) - centroid) @ axis).min())
    s_out = float(np.linalg.norm(axis_vec))
    span = s_out - s_min
    out = []
    for s in np.linspace(s_min + 0.05 * span, s_out - max(0.5 * outlet_radius_mm, 0.03 * span), n):
        origin = centroid + s * axis
        region = slice_region(volume, origin, axis)
        if region is not None and region.n_cells and region.area > 0:
            out.append((origin, axis, float(region.area), np.asarray(region.center_of_mass()),
                        _section_flow(region, axis)))
    return out


def _isobar_candidates(volume, outlet_centroid: np.ndarray, outlet_radius_mm: float, n: int) -> list[tuple]:
    """Planes fitted to pressure isosurfaces, highest pressure (upstream) first.

    In viscous flow an isobar spans the channel perpendicular to the flow, so its centroid and
    mean normal follow the path of the urine through a bent ureter or a UPJ on the side of the
    pelvis, where a straight axis would cut obliquely or miss the junction."""
    p = np.asarray(volume.point_data["Pressure"], dtype=float)
    lo, hi = float(np.min(p)), float(np.max(p))
    span = hi - lo
    levels = np.unique(np.concatenate([np.quantile(p, np.linspace(0.03, 0.97, n - n // 2)),
                                       lo + span * np.linspace(0.03, 0.97, n // 2)]))[::-1]
    out = []
    for level in levels:
        surface = volume.contour(isosurfaces=[float(level)], scalars="Pressure")
        if surface.n_cells == 0:
            continue
        pieces = surface.connectivity(extraction_mode="largest").extract_surface(algorithm="dataset_surface")
        tri = pieces.triangulate()
        faces = np.asarray(tri.faces).reshape(-1, 4)[:, 1:]
        pts = np.asarray(tri.points)
        cross = np.cross(pts[faces[:, 1]] - pts[faces[:, 0]], pts[faces[:, 2]] - pts[faces[:, 0]])
        normal = cross.sum(axis=0)
        if np.linalg.norm(normal) == 0:
            continue
        normal = _unit(normal)
        weights = np.linalg.norm(cross, axis=1)
        origin = (pts[faces].mean(axis=1) * weights[:, None]).sum(axis=0) / weights.sum()
        if np.linalg.norm(origin - outlet_centroid) < outlet_radius_mm:
            continue  # the isobar at the outlet cap itself
        if np.dot(outlet_centroid - origin, normal) < 0:
            normal = -normal  # look downstream
        region = slice_region(volume, origin, normal)
        if region is not None and region.n_cells and region.area > 0:
            out.append((origin, normal, float(region.area), np.asarray(region.center_of_mass()),
                        _section_flow(region, normal)))
    return out


def choose_sections(volume, outlet_centroid: Sequence[float], outlet_radius_mm: float,
                    n_samples: int = 24, method: str = "auto") -> list[Section]:
    """The three sections small (UPJ), medium and large, in that order (see the module doc).

    method: 'isobar' (planes fitted to pressure isosurfaces: they follow the flow path),
    'axis' (planes normal to the straight centroid-to-outlet axis) or 'auto' (isobar when the
    volume carries a non-constant `Pressure`, else axis)."""
    c = np.asarray(outlet_centroid, dtype=float)
    if method == "auto":
        has_p = "Pressure" in volume.point_data and np.ptp(np.asarray(volume.point_data["Pressure"])) > 0
        method = "isobar" if has_p else "axis"
    if method not in ("isobar", "axis"):
        raise ValueError(f"unknown section method {method!r}")
    candidates = (_isobar_candidates if method == "isobar" else _axis_candidates)(volume, c, outlet_radius_mm,
                                                                                  n_samples)
    if len(candidates) < 3:
        raise ValueError(f"fewer than three cross-sections found ({method} method)")
    if all(cand[4] is not None for cand in candidates):
        # a true cross-section carries the flow across it; a plane that runs along a tube (a
        # curved isobar in a wide pelvis can give one) cuts a long strip of large area with little
        # flux, or with the flow in its plane
        biggest = max(abs(cand[4][0]) for cand in candidates)
        crossing = [cand for cand in candidates if abs(cand[4][0]) >= CROSSING_FLUX_FRACTION * biggest
                    and cand[4][1] >= CROSSING_RATIO_MIN]
        if len(crossing) >= 3:
            candidates = crossing
    areas = [cand[2] for cand in candidates]
    i_large = int(np.argmax(areas))
    downstream = list(range(i_large + 1, len(candidates))) or list(range(len(candidates)))
    i_small = min(downstream, key=lambda i: areas[i])
    between = list(range(min(i_small, i_large) + 1, max(i_small, i_large)))
    target = math.sqrt(areas[i_small] * areas[i_large])
    pool = between or [i for i in range(len(candidates)) if i not in (i_small, i_large)]
    i_medium = min(pool, key=lambda i: abs(math.log(areas[i] / target)))
    out = []
    for label, i in (("small", i_small), ("medium", i_medium), ("large", i_large)):
        origin, normal, area, com, _ = candidates[i]
        out.append(Section(label, tuple(map(float, origin)), tuple(map(float, normal)), area,
                           tuple(map(float, com)), math.sqrt(area / math.pi)))
    return out


# A UPJ section of a 0.6 mm mesh is cut through a few dozen tetrahedra: drawn from those cells
# alone it is a mosaic of linear patches. The section is refined to at least this many points
# and the quadratic (P2) solution is sampled at each, which is what the solver computed.
SECTION_MIN_POINTS = 3000
SECTION_MAX_SUBDIVISIONS = 4


def _p2_tetra(detail) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3), cells (M, 10)) of an unstructured grid of quadratic tetrahedra."""
    cells = np.asarray(detail.cells)
    if detail.n_cells == 0 or len(cells) != 11 * detail.n_cells or not np.all(np.asarray(detail.celltypes) == 24):
        raise ValueError("the P2 solution must hold quadratic tetrahedra only (VTK type 24)")
    return np.asarray(detail.points, dtype=float), cells.reshape(-1, 11)[:, 1:]


def sample_p2(detail, points: np.ndarray, names: Sequence[str]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Point data `names` of the P2 solution `detail` (quadratic tetrahedra with straight sides)
    at `points` (K, 3), evaluated with the P2 basis in the containing tetrahedron; returns
    (name -> (K, ...) values, (K,) bool found). VTK's own probe is not used: on quadratic cells
    it returned values up to 25 % off the P2 interpolant at some interior points."""
    pv = _pv()
    nodes, cells = _p2_tetra(detail)
    linear = pv.UnstructuredGrid({pv.CellType.TETRA: cells[:, :4]}, nodes)
    ids = np.atleast_1d(np.asarray(linear.find_containing_cell(np.asarray(points, dtype=float)), dtype=np.int64))
    found = ids >= 0
    corner = nodes[cells[ids[found], :4]]                                   # (k, 4, 3)
    jac = np.transpose(corner[:, 1:] - corner[:, :1], (0, 2, 1))           # (k, 3, 3)
    rest = np.linalg.solve(jac, (np.asarray(points, dtype=float)[found] - corner[:, 0])[..., None])[..., 0]
    lam = np.concatenate([1.0 - rest.sum(axis=1, keepdims=True), rest], axis=1)      # barycentric (k, 4)
    basis = np.ascontiguousarray(p2_basis(lam)[:, VTK_QUADRATIC_TETRA_ORDER])   # (k, 10), VTK node order
    out = {}
    for name in names:
        values = np.asarray(detail.point_data[name], dtype=float)
        full = np.zeros((len(points),) + values.shape[1:])
        full[found] = np.einsum("kn,kn...->k...", basis, values[cells[ids[found]]])
        out[name] = full
    return out, found


def fine_section(volume, sec: Section, detail=None):
    """The section `sec` of `volume` (PolyData with the point data of `volume`). With `detail`
    (the P2 solution, quadratic tetrahedra, e.g. result_p2.vtu), the section is subdivided to at
    least SECTION_MIN_POINTS points and `detail`'s fields evaluated there with the P2 basis
    (`sample_p2`); points that no tetrahedron contains by round-off on the wall take their
    nearest section vertex's value. None when the plane misses the volume."""
    region = slice_region(volume, sec.origin, sec.normal)
    if region is None or detail is None:
        return region
    tri = region.triangulate()
    levels = 0
    while tri.n_points * 4 ** levels < SECTION_MIN_POINTS and levels < SECTION_MAX_SUBDIVISIONS:
        levels += 1
    fine = tri.subdivide(levels, subfilter="linear") if levels else tri.copy()
    names = [n for n in ("Velocity", "Pressure") if n in detail.point_data and n in region.point_data]
    values, found = sample_p2(detail, np.asarray(fine.points), names)
    out = fine.copy()
    out.point_data.clear()
    if not found.all():
        nearest = cKDTree(np.asarray(region.points)).query(np.asarray(fine.points)[~found])[1]
        for name in names:
            values[name][~found] = np.asarray(region.point_data[name], dtype=float)[nearest]
    for name in names:
        out.point_data[name] = values[name]
    if "Velocity" in values:
        out.point_data["VelocityMagnitude"] = np.linalg.norm(values["Velocity"], axis=1)
    return out


def section_values(volume, sections: Sequence[Section], field: str, detail=None) -> dict[str, np.ndarray]:
    """label -> point values of `field` on each section (for shared colour ranges)."""
    out = {}
    for sec in sections:
        region = fine_section(volume, sec, detail)
        out[sec.label] = np.asarray(region.point_data[field]) if region is not None else np.zeros(0)
    return out


def render_sections(volume, sections: Sequence[Section], field: str, clims: Mapping[str, tuple[float, float]],
                    scales_mm: Mapping[str, float], bar_title: str, title: str, cmap: str = "viridis",
                    size: tuple[int, int] = (900, 340), detail=None) -> bytes:
    """One image with a face-on panel per section (small, medium, large) coloured by the
    point field `field` (velocity magnitude or pressure); each panel has its own range from
    `clims` (label -> range shared between stages) and its scale from `scales_mm` (label ->
    section radius in mm, shared between stages), so that pre and post panels are comparable.
    `detail`: the P2 solution, sampled on a refined section (`fine_section`)."""
    pl = _plotter(size, shape=(1, len(sections)))
    aspect = size[1] * len(sections) / size[0]  # panel height / width
    for k, sec in enumerate(sections):
        pl.subplot(0, k)
        region = fine_section(volume, sec, detail)
        if region is None:
            continue
        pl.add_mesh(region, scalars=field, clim=clims[sec.label], cmap=cmap, show_edges=False,
                    # bar titles must differ between panels: pad with spaces
                    scalar_bar_args=_bar(bar_title + " " * k, "%.2g") | dict(
                        vertical=False, position_x=0.08, position_y=0.02, width=0.84, height=0.12,
                        title_font_size=12, label_font_size=11, n_labels=2))
        pl.add_mesh(region.extract_feature_edges(boundary_edges=True, feature_edges=False,
                                                 manifold_edges=False, non_manifold_edges=False),
                    color=SECTION_COLOURS.get(sec.label, "black"), line_width=3)
        pl.add_text(f"{sec.label}: {sec.area_mm2:.3g} mm\u00b2", position="upper_left", font_size=9,
                    color="black")
        _, upv = _screen_axes(sec.normal, (0.0, 0.0, 1.0))  # looking downstream
        # room for the label above and the colour bar below the section
        view = View(tuple(sec.normal), tuple(upv), 1.45 * float(scales_mm[sec.label]) * max(1.0, aspect))
        _place_camera(pl, sec.centroid, view)
    if title:
        pl.subplot(0, 0)
        pl.add_text(title, position="lower_left", font_size=8, color="#444444")
    return _png(pl)
