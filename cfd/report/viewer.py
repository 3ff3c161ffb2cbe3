"""The report's interactive 3-D view: per stage, the wall coloured by wall shear stress or by
pressure, turned with the mouse (drag), zoomed with the wheel, reset by a double click.

Everything is inside the one HTML file and works offline: the geometry and the colours of each
stage as base64 arrays in a `<script type="application/json">` block (float32 positions in mm
about the stage's centre, uint32 triangles, uint8 RGB per vertex and field), and one small
viewer of our own (workflow/report/viewer3d.js, inline) that draws them with WebGL, or on a 2-D
canvas where WebGL is missing. The colours use the still images' maps and ranges (WSS: magma,
log scale; pressure: plasma), so that a view and its image agree. Both stages share one scale.
A wall of more than MAX_TRIANGLES triangles is decimated first (its values then taken from the
nearest original vertex).
"""
from __future__ import annotations

import base64
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from cfd.report.html_parts import esc, pair_class
from cfd.report.inputs import STAGE_TITLES, STAGES, StageData
from cfd.report.quantities import format_value
from foundation.errors import EnvironmentFailure

VIEWER_SCRIPT = Path(__file__).resolve().parents[2] / "workflow" / "report" / "viewer3d.js"
MAX_TRIANGLES = 40_000
VIEW_SIZE = (600, 450)
FIELDS = {"wss": ("WSS_magnitude", "magma", True, "wall shear stress (Pa)"),
          "pressure": ("Pressure", "plasma", False, "pressure (Pa)")}


def _b64(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array).tobytes()).decode("ascii")


def colours(values: np.ndarray, clim: tuple[float, float], cmap: str, log_scale: bool) -> np.ndarray:
    """(n, 3) uint8 RGB of `values` (n,) on the colour map `cmap` over `clim` (log10 when `log_scale`)."""
    from matplotlib import colormaps   # heavy: only a report with a 3-D view needs it

    lo, hi = (float(c) for c in clim)
    v = np.asarray(values, dtype=np.float64)
    if log_scale:
        lo, hi = np.log10(max(lo, 1e-300)), np.log10(max(hi, 1e-300))
        v = np.log10(np.maximum(v, 1e-300))
    t = np.clip((v - lo) / (hi - lo), 0.0, 1.0) if hi > lo else np.zeros_like(v)
    return np.round(255 * colormaps[cmap](t)[:, :3]).astype(np.uint8)


def wall_arrays(wall) -> tuple[np.ndarray, np.ndarray, dict[str, np.ndarray]]:
    """(points (n, 3) mm, triangles (m, 3), {field: values (n,)}) of a stage's wall, decimated to at
    most MAX_TRIANGLES triangles."""
    surface = wall.triangulate() if not wall.is_all_triangles else wall
    points = np.asarray(surface.points, dtype=np.float64)
    values = {key: np.asarray(surface.point_data[name], dtype=np.float64) for key, (name, *_) in FIELDS.items()}
    if surface.n_cells > MAX_TRIANGLES:
        coarse = surface.decimate(1.0 - MAX_TRIANGLES / surface.n_cells)
        nearest = cKDTree(points).query(np.asarray(coarse.points))[1]
        values = {key: v[nearest] for key, v in values.items()}
        surface, points = coarse, np.asarray(coarse.points, dtype=np.float64)
    triangles = np.asarray(surface.faces, dtype=np.int64).reshape(-1, 4)[:, 1:]
    return points, triangles, values


def stage_view(data: StageData, ranges: Mapping[str, tuple[float, float]], scale_mm: float) -> dict[str, Any]:
    """The JSON record of one stage's view (see the module docstring)."""
    points, triangles, values = wall_arrays(data.wall)
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    record: dict[str, Any] = {"stage": data.name, "title": STAGE_TITLES[data.name], "scale_mm": float(scale_mm),
                              "positions": _b64((points - centre).astype(np.float32)),
                              "triangles": _b64(triangles.astype(np.uint32)),
                              "vertices": int(len(points)), "count": int(len(triangles)), "colours": {}}
    for key, (_, cmap, log_scale, _) in FIELDS.items():
        record["colours"][key] = _b64(colours(values[key], ranges[key], cmap, log_scale))
    return record


def _legend(key: str, clim: tuple[float, float]) -> str:
    from matplotlib import colormaps   # heavy: as in `colours`

    _, cmap, log_scale, label = FIELDS[key]
    stops = np.round(255 * colormaps[cmap](np.linspace(0.0, 1.0, 9))[:, :3]).astype(int)
    gradient = ", ".join(f"rgb({r},{g},{b})" for r, g, b in stops)
    return (f'<span class="legend" data-field="{key}"><span class="bar" style="background: linear-gradient(to right, '
            f'{gradient})"></span> {esc(label)}: {esc(format_value(clim[0]))} to {esc(format_value(clim[1]))} '
            f"({'log scale' if log_scale else 'linear'})</span>")


def viewer_section(stages: Mapping[str, StageData], notes: Mapping[str, Any]) -> str:
    """The HTML of the interactive views (one canvas and one data block per stage) and the viewer
    script; '' when no stage has a wall to show."""
    names = [s for s in STAGES if s in stages]
    if not names:
        return ""
    ranges = {"wss": tuple(notes["wss_range_Pa"]), "pressure": tuple(notes["pressure_range_Pa"])}
    extent = max(float(np.ptp(np.asarray(stages[s].wall.points), axis=0).max()) for s in names)
    figures = []
    for s in names:
        record = stage_view(stages[s], ranges, 0.5 * extent)
        blob = json.dumps(record, separators=(",", ":"))
        figures.append(
            f'<figure class="view3d"><canvas class="view3d" id="view3d-{s}" data-stage="{s}" '
            f'width="{VIEW_SIZE[0]}" height="{VIEW_SIZE[1]}" aria-label="interactive 3-D view, '
            f'{esc(STAGE_TITLES[s].lower())}"></canvas>'
            f'<script type="application/json" id="view3d-data-{s}">{blob}</script>'
            f'<figcaption><span class="stage-{s}">{STAGE_TITLES[s]}</span></figcaption></figure>')
    buttons = "".join(f'<button type="button" data-view3d-field="{k}">{esc(FIELDS[k][3].split(" (")[0])}</button>'
                      for k in FIELDS)
    cls = pair_class(len(names))
    together = "both stages" if len(names) == 2 else "every stage"
    legends = " ".join(_legend(k, ranges[k]) for k in FIELDS)
    return ("<h2>Interactive 3-D view</h2>"
            f'<div class="view3d-controls">Colour by: {buttons}</div>'
            f'<div class="{cls}">{"".join(figures)}</div>'
            f'<p class="note">Drag to turn, scroll to zoom, double-click to reset; {together} at the same '
            f"scale and colour range as the images above. {legends}</p>" + viewer_script())


def viewer_script() -> str:
    """The viewer's JavaScript as one inline <script> (no request, no library)."""
    try:
        code = VIEWER_SCRIPT.read_text(encoding="utf-8")
    except OSError as err:
        raise EnvironmentFailure(f"the report's 3-D viewer is missing from the installation ({err.strerror})",
                                 VIEWER_SCRIPT) from None
    return f"<script>\n{code}\n</script>"
