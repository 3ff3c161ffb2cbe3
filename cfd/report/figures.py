"""The report's pictures as PNG bytes: renderings of each stage (`cfd.render`) with shared
cameras and colour ranges, and the matplotlib plots of the viscosity and flow-rate sweeps."""
from __future__ import annotations

import io
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from cfd import sweeps as sw
from cfd.report.inputs import STAGE_TITLES, StageData, outlet_face

RENDER_SIZE = (600, 450)
_STAGE_COLOURS = {"pre": "#b4531e", "virtual": "#2a8f5a", "post": "#1f6fd1"}
# line and marker fill of each stage in the viscosity plot (its colours are the quantities')
_STAGE_LINES = {"pre": ("-", "full"), "virtual": ("--", "left"), "post": (":", "none")}


# ----------------------------------------------------------------------------- renderings

def render_stage_images(stages: Mapping[str, StageData], size: tuple[int, int] = RENDER_SIZE
                        ) -> tuple[dict[str, dict[str, bytes]], dict[str, Any]]:
    """All renderings per stage with shared cameras and colour ranges. Returns
    ({stage: {image key: png}}, notes) where notes holds the ranges and sections used."""
    from cfd import render as R  # heavy (pyvista, VTK): loaded only when a report is rendered

    names = list(stages)
    geometry = {s: (stages[s].surface if stages[s].surface is not None else stages[s].wall) for s in names}
    view = R.common_view([np.asarray(stages[s].wall.points) for s in names], size=size)
    oblique = R.common_view([np.asarray(geometry[s].points) for s in names], *R.OBLIQUE, size=size)
    sections: dict[str, list] = {}
    section_error: dict[str, str] = {}
    for s in names:
        outlet = outlet_face(stages[s])
        try:
            sections[s] = R.choose_sections(stages[s].volume, outlet["centroid"], float(outlet.get("radius_mm") or 0))
        except ValueError as err:
            section_error[s] = str(err)
    wss = R.positive_range([stages[s].wall.point_data["WSS_magnitude"] for s in names])
    pres = R.linear_range([stages[s].wall.point_data["Pressure"] for s in names])
    speed = R.positive_range([stages[s].volume.point_data["VelocityMagnitude"] for s in names],
                             upper_percentile=100.0)
    images: dict[str, dict[str, bytes]] = {s: {} for s in names}
    for s in names:
        d, title = stages[s], STAGE_TITLES[s]
        images[s]["geometry"] = R.render_geometry(geometry[s], d.caps, oblique, sections.get(s, ()),
                                                  title=title, size=size)
        images[s]["streamlines"] = R.render_streamlines(d.volume, d.wall, R.inlet_seeds(d.caps, d.faces, volume=d.volume), speed,
                                                        view, title, size=size)
        images[s]["wss"] = R.render_wall_scalar(d.wall, "WSS_magnitude", wss, view, title, "WSS (Pa)",
                                                cmap="magma", log_scale=True, size=size)
        images[s]["pressure"] = R.render_wall_scalar(d.wall, "Pressure", pres, view, title, "pressure (Pa)",
                                                     cmap="plasma", size=size)
    labelled = [s for s in names if s in sections]
    if labelled:
        for field_name, key, bar in (("VelocityMagnitude", "sections_velocity", "speed (m/s)"),
                                     ("Pressure", "sections_pressure", "pressure (Pa)")):
            values = {s: R.section_values(stages[s].volume, sections[s], field_name, stages[s].detail)
                      for s in labelled}
            clims = {lab: R.linear_range([values[s][lab] for s in labelled]) for lab in ("small", "medium", "large")}
            scales = {lab: max(next(x for x in sections[s] if x.label == lab).equivalent_radius_mm for s in labelled)
                      for lab in clims}
            for s in labelled:
                images[s][key] = R.render_sections(stages[s].volume, sections[s], field_name, clims, scales, bar,
                                                   "", cmap="viridis" if key == "sections_velocity" else "plasma",
                                                   size=(int(size[0] * 1.5), int(size[1] * 0.76)),
                                                   detail=stages[s].detail)
    notes = {"view_height_mm": 2 * view.parallel_scale, "wss_range_Pa": wss, "pressure_range_Pa": pres,
             "speed_range_m_s": speed, "sections": sections, "section_error": section_error}
    return images, notes


# ----------------------------------------------------------------------------- sweep plots

def _pyplot():
    import matplotlib  # heavy: loaded only when a sweep is plotted, and its backend set first

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _plot_png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    import matplotlib.pyplot as plt  # heavy: already loaded by `_pyplot` for this figure

    plt.close(fig)
    return buf.getvalue()


def viscosity_plot(rows_by_stage: Mapping[str, tuple[float, list[sw.SweepRow]]]) -> bytes:
    """Relative deviation (%) of each sweep quantity versus the viscosity change (%), per stage
    (`quantities.viscosity_sweep_rows`), with the Stokes predictions as dashed lines."""
    names = list(sw.SWEEP_QUANTITIES)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.6, 4.0))
    markers = dict(zip(names, "osD^v"))
    colours = dict(zip(names, ["#17324d", "#2a9d8f", "#8ab17d", "#e76f51", "#b42318"]))
    for s, (_, rows) in rows_by_stage.items():
        x = [100 * r.relative_change_viscosity for r in rows]
        for name in names:
            y = [100 * r.deviation[name] if r.deviation[name] is not None else np.nan for r in rows]
            line, fill = _STAGE_LINES[s]
            ax.plot(x, y, marker=markers[name], color=colours[name], linestyle=line,
                    label=f"{name} ({s})", markersize=6, fillstyle=fill)
    lim = max(abs(100 * r.relative_change_viscosity) for _, rows in rows_by_stage.values() for r in rows) * 1.2
    ax.plot([-lim, lim], [-lim, lim], "--", color="grey", lw=1, label="Stokes: pressure, WSS \u221d \u03bc")
    ax.plot([-lim, lim], [0, 0], "-.", color="grey", lw=1, label="Stokes: velocity unchanged")
    ax.set_xlabel("viscosity change (%)")
    ax.set_ylabel("deviation from the reference (%)")
    ax.grid(alpha=0.3)
    # one legend column per stage past two: the virtual post's entries would run into the curves
    ax.legend(fontsize=7, ncol=max(2, len(rows_by_stage)), loc="upper left")
    fig.tight_layout()
    return _plot_png(fig)


def pressure_flow_plot(curves: Mapping[str, sw.PressureFlowCurve]) -> bytes:
    """Pressure drop (cmH2O, log scale) versus inflow (mL/min) per stage, computed points and the
    fitted curve, over Whitaker's bands."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7.6, 4.2))
    all_dp = [p for c in curves.values() for p in c.dp_cmH2O if p > 0] + \
             [c.dp_at_whitaker_cmH2O for c in curves.values() if c.dp_at_whitaker_cmH2O > 0]
    y_lo = min(min(all_dp) / 3.0, 1.0) if all_dp else 0.01
    y_hi = max(max(all_dp) * 2.0, 40.0) if all_dp else 40.0
    ax.axhspan(y_lo, sw.WHITAKER_UNOBSTRUCTED_CMH2O, color="#1a7f37", alpha=0.10)
    ax.axhspan(sw.WHITAKER_UNOBSTRUCTED_CMH2O, sw.WHITAKER_OBSTRUCTED_CMH2O, color="#b7791f", alpha=0.15)
    ax.axhspan(sw.WHITAKER_OBSTRUCTED_CMH2O, y_hi, color="#b42318", alpha=0.10)
    q_max = max(max(c.flow_ml_min) for c in curves.values())
    x_hi = max(q_max, sw.WHITAKER_FLOW_ML_MIN) * 1.08
    for y, text in ((math.sqrt(y_lo * sw.WHITAKER_UNOBSTRUCTED_CMH2O), "unobstructed (< 15 cmH\u2082O)"),
                    (18.2, "equivocal"), (min(30.0, y_hi / 1.2), "obstructed (> 22 cmH\u2082O)")):
        ax.text(0.02 * x_hi, y, text, fontsize=8, va="center", color="#333")
    ax.axvline(sw.WHITAKER_FLOW_ML_MIN, color="grey", ls=":", lw=1)
    qq = np.linspace(0.0, x_hi, 100)[1:]
    for s, c in curves.items():
        ax.plot(c.flow_ml_min, c.dp_cmH2O, "o", color=_STAGE_COLOURS[s], label=f"{STAGE_TITLES[s]} (computed)")
        ax.plot(qq, [c.predict(x) for x in qq], "-", color=_STAGE_COLOURS[s], lw=1.2,
                label=f"{STAGE_TITLES[s]}: fit a\u00b7Q + b\u00b7Q\u00b2")
    ax.set_yscale("log")
    ax.set_ylim(y_lo, y_hi)
    ax.set_xlim(0, x_hi)
    ax.set_xlabel("inflow Q (mL/min)")
    ax.set_ylabel("pressure drop (cmH\u2082O, log scale)")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    return _plot_png(fig)
