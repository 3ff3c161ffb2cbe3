"""HTML pieces of the report: escaping, embedded figures, finding cards, the pre / (virtual post) /
post summary table, the lead and in-short text, the virtual pyeloplasty's record, methods,
reconstruction metrics and provenance.

Every image is embedded as a base64 PNG data URI; values carry data- attributes (data-stage,
data-key, data-value, ...) so that tests and scripts can read the numbers back.
"""
from __future__ import annotations

import base64
import html
import json
from collections.abc import Mapping, Sequence
from typing import Any

from cfd import sweeps as sw
from cfd.report.inputs import MEASURED, STAGE_TITLES, STAGES, StageData
from cfd.report.quantities import format_change, format_value, metric_value, relative_change_pct
from foundation.json_file import read_json


def esc(text: Any) -> str:
    """`text` as HTML text or attribute value (quotes escaped)."""
    return html.escape(str(text), quote=True)


def _img(png: bytes, alt: str, width: int | None = None, height: int | None = None) -> str:
    size = f' width="{width}" height="{height}"' if width and height else ""
    return (f'<img src="data:image/png;base64,{base64.b64encode(png).decode("ascii")}" '
            f'alt="{esc(alt)}"{size}>')


def _png_size(png: bytes) -> tuple[int, int]:
    return int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")


def figure(png: bytes, alt: str, caption: str = "", cls: str = "") -> str:
    """A <figure> with the PNG embedded at its pixel size and an optional caption (HTML)."""
    w, h = _png_size(png)
    cap = f"<figcaption>{caption}</figcaption>" if caption else ""
    return f'<figure class="{cls}">{_img(png, alt, w, h)}{cap}</figure>'


def pair_class(n: int) -> str:
    """The CSS class of `n` stage figures side by side: two or three columns, or one."""
    return {2: "pair", 3: "pair triple"}.get(n, "pair single")


def image_pair(images: Mapping[str, Mapping[str, bytes]], key: str, alt: str, caption: str,
               wide: bool = False) -> str:
    """The `key` image of each stage side by side (stacked when `wide`), '' when none has it."""
    stages = [s for s in STAGES if s in images and key in images[s]]
    if not stages:
        return ""
    figs = "".join(figure(images[s][key], f"{alt}, {STAGE_TITLES[s].lower()}",
                          f'<span class="stage-{s}">{STAGE_TITLES[s]}</span>', "wide" if wide else "")
                   for s in stages)
    cls = pair_class(1 if wide else len(stages))
    return f'<div class="{cls}">{figs}</div><p class="note">{caption}</p>'


# ----------------------------------------------------------------------------- summary table

# (key, label, unit, change mode: 'rel' relative %, 'pp' difference in percentage points, None)
# Rows whose decrease after surgery is the hoped-for outcome get a green/red change colour.
_LOWER_IS_BETTER = {"pressure_drop_Pa", "pressure_drop_cmH2O", "resistance_Pa_s_per_mL",
                    "resistance_cmH2O_per_mL_min", "dissipation_W"}
_ROWS: list[tuple[str, str, str, str | None]] = [
    ("#Pressure and resistance", "", "", None),
    ("pressure_drop_Pa", "Pressure drop, inlets to outlet", "Pa", "rel"),
    ("pressure_drop_cmH2O", "Pressure drop, inlets to outlet", "cmH\u2082O", "rel"),
    ("resistance_Pa_s_per_mL", "Hydraulic resistance", "Pa\u00b7s/mL", "rel"),
    ("resistance_cmH2O_per_mL_min", "Hydraulic resistance", "cmH\u2082O per mL/min", "rel"),
    ("#Flow", "", "", None),
    ("inflow_mL_min", "Total inflow (urine production)", "mL/min", None),
    ("split:*", "Share of the inflow through {name}", "%", "pp"),
    ("outlet_velocity_mean_m_s", "Mean velocity at the outlet (UPJ): flow / area", "m/s", "rel"),
    ("outlet_velocity_peak_m_s", "Peak velocity near the outlet (within one outlet radius)", "m/s", "rel"),
    ("velocity_mean_m_s", "Mean speed in the collecting system (volume average)", "m/s", "rel"),
    ("velocity_max_m_s", "Peak velocity anywhere", "m/s", "rel"),
    ("reynolds", "Reynolds number (inertia / viscosity)", "\u2013", "rel"),
    ("dissipation_W", "Viscous dissipation (energy lost to friction)", "W", "rel"),
    ("#Wall shear stress (friction of the urine on the wall)", "", "", None),
    ("wss_mean_Pa", "Mean WSS (area-weighted)", "Pa", "rel"),
    ("wss_p99_Pa", "99th-percentile WSS", "Pa", "rel"),
    ("wss_max_Pa", "Peak WSS", "Pa", "rel"),
    ("#Geometry and mesh", "", "", None),
    ("volume_mL", "Volume of the meshed collecting system", "mL", "rel"),
    ("outlet_area_mm2", "Outlet (UPJ) cross-section area", "mm\u00b2", "rel"),
    ("tetrahedra", "Tetrahedra", "\u2013", None),
    ("points", "Mesh vertices", "\u2013", None),
    ("dofs", "Unknowns of the flow problem", "\u2013", None),
    ("min_dihedral_deg", "Smallest dihedral angle", "\u00b0", None),
    ("p1_dihedral_deg", "1st percentile of the per-tetrahedron smallest dihedral angle", "\u00b0", None),
    ("#Solution quality", "", "", None),
    ("model", "Flow model", "", None),
    ("viscosity_Pa_s", "Urine viscosity", "Pa\u00b7s", None),
    ("mass_balance_pct", "Mass-balance error (inflow vs outflow)", "%", None),
    ("iterations", "Solver iterations", "\u2013", None),
    ("wall_time_s", "Solver wall time", "s", None),
]


def compared_stages(stages) -> list[str]:
    """The stages compared with the pre-operative one (virtual post, post), where pre is given."""
    return [s for s in STAGES[1:] if s in stages and "pre" in stages]


def summary_table(quantities: Mapping[str, Mapping[str, Any]]) -> str:
    """The pre / (virtual post) / post / change table; each value cell carries data-key and
    data-value, each change cell data-change and data-change-of (its stage)."""
    stages = [s for s in STAGES if s in quantities]
    compared = compared_stages(stages)
    head = "".join(f'<th class="stage-{s}">{STAGE_TITLES[s]}</th>' for s in stages)
    head += "".join(f"<th>Change {'virtual post' if s == 'virtual' else 'post'} vs pre</th>" for s in compared)
    rows = [f"<table class=\"summary\"><thead><tr><th>Quantity</th><th class=\"unit\">Unit</th>{head}</tr></thead><tbody>"]
    ncol = 2 + len(stages) + len(compared)
    for key, label, unit, mode in _ROWS:
        if key.startswith("#"):
            rows.append(f'<tr class="group"><td colspan="{ncol}">{esc(key[1:])}</td></tr>')
            continue
        keys = [key]
        if key.endswith("*"):
            prefix = key[:-1]
            keys = sorted({k for s in stages for k in quantities[s] if k.startswith(prefix)})
        for k in keys:
            name = k.split(":", 1)[1] if ":" in k else ""
            cells = []
            for s in stages:
                v = quantities[s].get(k)
                data_value = "" if v is None else esc(repr(float(v)) if isinstance(v, float) else v)
                cells.append(f'<td data-stage="{s}" data-key="{esc(k)}" data-value="{data_value}">'
                             f"{esc(format_value(v))}</td>")
            cells += [_change_cell(k, mode, quantities["pre"].get(k), quantities[s].get(k), s) for s in compared]
            rows.append(f"<tr><td>{esc(label.format(name=name))}</td><td class=\"unit\">{esc(unit)}</td>"
                        f"{''.join(cells)}</tr>")
    rows.append("</tbody></table>")
    return "\n".join(rows)


def _change_cell(key: str, mode: str | None, pre: Any, post: Any, of: str = "post") -> str:
    """The post-versus-pre cell of one row: relative % ('rel'), percentage points ('pp') or empty."""
    numeric = all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in (pre, post))
    if mode == "rel" and numeric:
        pct = relative_change_pct(pre, post)
        cls = "" if pct is None or pct == 0 or key not in _LOWER_IS_BETTER else (
            " change-down" if pct < 0 else " change-up")
        return (f'<td class="change{cls}" data-key="{esc(key)}" data-change-of="{of}" '
                f'data-change="{"" if pct is None else repr(pct)}">{format_change(pct)}</td>')
    if mode == "pp" and numeric:
        return (f'<td class="change" data-key="{esc(key)}" data-change-of="{of}">'
                f"{format_change(post - pre, points=True)}</td>")
    return "<td></td>"


# ----------------------------------------------------------------------------- findings, lead, methods

def _card(label: str, value: str, detail: str = "") -> str:
    return (f'<div class="card"><div class="label">{label}</div><div class="value">{value}</div>'
            f'<div class="detail">{detail}</div></div>')


def findings(q: Mapping[str, Mapping[str, Any]], curves: Mapping[str, sw.PressureFlowCurve]) -> str:
    """The key-number cards (pressure drop, resistance, WSS, UPJ velocity, Whitaker) and the
    in-short paragraph. The measured stages read pre \u2192 post; the virtual post gets its own line."""
    stages = [s for s in MEASURED if s in q] or [s for s in STAGES if s in q]

    def trend(key: str, unit: str) -> tuple[str, str]:
        values = " \u2192 ".join(format_value(q[s].get(key)) for s in stages) + f" {unit}"
        detail = (f"{format_change(relative_change_pct(q['pre'].get(key), q['post'].get(key)))} after surgery"
                  if len(stages) == 2 else STAGE_TITLES[stages[0]])
        if "virtual" in q and stages != ["virtual"]:
            change = relative_change_pct(q["pre"].get(key), q["virtual"].get(key)) if "pre" in q else None
            detail += (f'<br><span class="stage-virtual">virtual post (pyeloplasty)</span>: '
                       f"{format_value(q['virtual'].get(key))} {unit}"
                       + (f" ({format_change(change)} vs pre)" if change is not None else ""))
        return values, detail

    dp_value, dp_detail = trend("pressure_drop_Pa", "Pa")
    dp_detail = (" \u2192 ".join(format_value(q[s].get("pressure_drop_cmH2O")) for s in stages)
                 + f" cmH\u2082O<br>{dp_detail}")
    cards = [_card("Pressure drop (pelvis to UPJ)", dp_value, dp_detail),
             _card("Hydraulic resistance", *trend("resistance_Pa_s_per_mL", "Pa\u00b7s/mL")),
             _card("99th-percentile wall shear stress", *trend("wss_p99_Pa", "Pa")),
             _card("Mean velocity at the UPJ", *trend("outlet_velocity_mean_m_s", "m/s"))]
    if curves:
        parts = []
        for s, c in curves.items():
            cls = sw.whitaker_class(c.dp_at_whitaker_cmH2O)
            model = f" ({c.flow_model})" if c.flow_model else ""
            parts.append(f'{STAGE_TITLES[s]}: {format_value(c.dp_at_whitaker_cmH2O)} cmH\u2082O{model} '
                         f'<span class="badge {cls}">{cls}</span>')
        cards.append(_card("Virtual Whitaker test (10 mL/min)", "", "<br>".join(parts)))
    return f'<div class="findings">{"".join(cards)}</div>' + _in_short(q, curves)


def in_short_sentence(q: Mapping[str, Mapping[str, Any]]) -> str | None:
    """One plain-language sentence on the change after surgery (None without both measured
    stages), and one on the virtual pyeloplasty's prediction where there is one."""
    virtual = _virtual_sentence(q)
    if not all(s in q for s in MEASURED):
        return virtual
    pre, post = q["pre"], q["post"]
    change = relative_change_pct(pre.get("pressure_drop_Pa"), post.get("pressure_drop_Pa"))
    if change is None:
        return None
    verb = "fell" if change < 0 else "rose" if change > 0 else "did not change"
    text = (f"After surgery, the pressure needed to drain {format_value(pre.get('inflow_mL_min'))} mL/min "
            f"{verb} from {format_value(pre['pressure_drop_Pa'])} to {format_value(post['pressure_drop_Pa'])} Pa "
            f"({format_change(change)})")
    wss = relative_change_pct(pre.get("wss_p99_Pa"), post.get("wss_p99_Pa"))
    if wss is not None:
        text += f", and the high (99th-percentile) wall shear stress changed by {format_change(wss)}"
    return text + "." + (f" {virtual}" if virtual else "")


def _virtual_sentence(q: Mapping[str, Mapping[str, Any]]) -> str | None:
    """The virtual pyeloplasty's predicted change of the pressure drop (None without pre and virtual)."""
    if not all(s in q for s in ("pre", "virtual")):
        return None
    pre, virtual = q["pre"].get("pressure_drop_Pa"), q["virtual"].get("pressure_drop_Pa")
    change = relative_change_pct(pre, virtual)
    if change is None:
        return None
    return (f"The virtual pyeloplasty (the pre-operative geometry with its UPJ narrowing widened) predicts "
            f"{format_value(virtual)} Pa instead of {format_value(pre)} Pa ({format_change(change)}).")


def _in_short(q: Mapping[str, Mapping[str, Any]], curves: Mapping[str, sw.PressureFlowCurve]) -> str:
    sentence = in_short_sentence(q)
    if sentence is None:
        return ""
    if all(s in curves for s in MEASURED):
        a, b = (curves[s].dp_at_whitaker_cmH2O for s in MEASURED)
        ca, cb = sw.whitaker_class(a), sw.whitaker_class(b)
        bands = f"both in Whitaker's {ca} band" if ca == cb else f"Whitaker's {ca} and {cb} bands"
        sentence += (f" At the Whitaker perfusion of 10 mL/min the model gives {format_value(a)} cmH\u2082O before "
                     f"and {format_value(b)} cmH\u2082O after surgery ({bands}; see the caveats below).")
    if "virtual" in curves:
        v = curves["virtual"].dp_at_whitaker_cmH2O
        sentence += (f" The virtual post's Whitaker reading is {format_value(v)} cmH\u2082O "
                     f"({sw.whitaker_class(v)}).")
    return f"<p><b>In short:</b> {esc(sentence)}</p>"


def lead(q: Mapping[str, Mapping[str, Any]]) -> str:
    """The opening paragraph: what is compared and how to read the key numbers."""
    inflow = next((q[s]["inflow_mL_min"] for s in STAGES if s in q and q[s].get("inflow_mL_min")), None)
    flow_text = f"{format_value(inflow)} mL/min" if inflow else "the prescribed inflow"
    given = [s for s in MEASURED if s in q] or [s for s in STAGES if s in q]
    if len(given) == 2:
        opening = ("This report compares the computed flow of urine through the collecting system (calyces and "
                   "renal pelvis down to the ureteropelvic junction, UPJ) reconstructed from the MR urograms before "
                   "and after surgery.")
    else:
        missing = next(STAGE_TITLES[s].lower() for s in MEASURED if s not in q)
        opening = (f'<span data-single-stage="{given[0]}">This report shows the {STAGE_TITLES[given[0]].lower()} '
                   "stage alone</span>: the computed flow of urine through the collecting system (calyces and renal "
                   "pelvis down to the ureteropelvic junction, UPJ) reconstructed from its MR urogram. No "
                   f"{missing} results were given, so nothing is compared before and after surgery.")
    if "virtual" in q and given != ["virtual"]:
        opening += (' Beside them, the <span class="stage-virtual">virtual post (pyeloplasty)</span> is the '
                    "pre-operative geometry with its UPJ narrowing replaced by the wide funnel of an Anderson-Hynes "
                    "dismembered pyeloplasty, meshed and solved the same way: a prediction of what the operation "
                    "would change, not a measurement.")
    return (f"<p class=\"lead\">{opening} The key number is the <b>pressure drop</b>: how much higher the "
            "pressure in the renal pelvis must be than at the UPJ outlet to drain the urine produced, here "
            f"{flow_text} (a physiological urine output of one kidney). The <b>hydraulic resistance</b> is that "
            "pressure per unit flow. Lower values after surgery mean the kidney drains more easily. Wall shear "
            "stress (WSS) is the friction of the flowing urine on the lining; it is highest where the channel is "
            "narrow. The numbers come from a computer model of a rigid, reconstructed geometry: they exclude "
            "bladder pressure, the ureter below the outlet, peristalsis and the compliance of the wall, and are "
            "meant for comparing pre- with post-operative anatomy rather than as absolute clinical "
            "measurements.</p>")


def methods(stages: Mapping[str, StageData], q: Mapping[str, Mapping[str, Any]], notes: Mapping[str, Any]) -> str:
    """The methods and limitations list: model, regime, images, cross-sections, velocities."""
    models = sorted({str(q[s].get("model")) for s in q})
    res = [q[s].get("reynolds") for s in q if q[s].get("reynolds") is not None]
    regime = (f"The Reynolds number is at most {format_value(max(res))}: viscous forces dominate and Stokes flow "
              "is the appropriate model (the k-epsilon turbulence model of the paper does not fit this regime)."
              if res and max(res) <= 1 else
              "The Reynolds number exceeds 1 somewhere, so inertia matters (a Navier-Stokes solve is advisable "
              "where the summary says Stokes)." if res else "")
    solver_notes = [f"{STAGE_TITLES[s]}: {esc(d.summary['regime_note'])}" for s, d in stages.items()
                    if isinstance(d.summary.get("regime_note"), str)]
    if solver_notes:
        regime += " The solver noted: " + " ".join(solver_notes)
    sec = notes.get("section_error") or {}
    sec_text = "" if not sec else " Sections could not be chosen for: " + "; ".join(
        f"{s} ({esc(m)})" for s, m in sec.items()) + "."
    return ("<h2>Methods and limitations</h2><ul>"
            f"<li>Steady incompressible flow ({esc(', '.join(models))}), Taylor-Hood P2-P1 finite elements. "
            "Inflow through the inlets (calyceal openings) split by area with a parabolic profile; zero pressure "
            "at the outlet; no slip on a rigid wall.</li>"
            f"<li>{regime} For Stokes flow with a prescribed inflow the velocity does not depend on the viscosity, "
            "and pressure and wall shear stress are proportional to it (see the viscosity sweep).</li>"
            "<li>Images: anterior view (the patient's right on the left of the image), the same scale and colour "
            "range for pre- and post-operative images so they can be compared directly; wall shear stress and "
            "speed on logarithmic colour scales because they vary by orders of magnitude between pelvis and UPJ. "
            f"Image height {format_value(notes.get('view_height_mm'))} mm.</li>"
            "<li>Cross-sections (the paper's small, medium and large planes): candidate planes follow the urine "
            "from the inlets to the outlet, each fitted to a surface of equal computed pressure (in slow viscous "
            "flow such a surface crosses the channel at right angles, so the planes stay perpendicular to a bent "
            "ureter or a junction on the side of the pelvis). <i>Large</i> is the widest section, <i>small</i> "
            "the narrowest one between it and the outlet (the UPJ), <i>medium</i> the section between them "
            "closest to the geometric mean of their areas. Only planes the urine crosses count: a plane must "
            "carry at least half the largest flow of any candidate, and the flow through it must be mostly "
            "normal to it (a plane running along a tube is left out). In each plane the piece nearest the "
            "plane's centre is shown, looking downstream, with the solver's quadratic (P2) velocity and its "
            f"pressure evaluated at a few thousand points of each section.{sec_text}</li>"
            "<li>Peak velocity near the outlet: the largest speed within one outlet radius upstream of the outlet "
            "cap. Mean velocity at the outlet: outlet flow divided by outlet area.</li>"
            + ("<li>Virtual post (pyeloplasty): a computed operation on the pre-operative surface (`kidmesh "
               "pyeloplasty`), with the pre-operative inlets and outlet, the same inflow and model; its sweeps are "
               "on one mesh, so it has no mesh-convergence study of its own. It shows the effect of widening the "
               "UPJ alone: the healing, the pelvis's change after surgery and the reconstruction's error on the "
               "narrowing are not in it.</li>" if "virtual" in stages else "")
            + "</ul>")


# ----------------------------------------------------------------------------- the virtual pyeloplasty

# (label, unit, where in the record of `kidmesh pyeloplasty --json`: a key path)
_PYELOPLASTY_ROWS: list[tuple[str, str, tuple[str, ...]]] = [
    ("Radius of the narrowing before (UPJ, section radius)", "mm", ("narrowing_before", "radius_mm")),
    ("Length of the narrowed segment", "mm", ("narrowing_before", "length_mm")),
    ("Radius of the ureter below the narrowing", "mm", ("narrowing_before", "ureter_radius_mm")),
    ("Target radius of the anastomosis", "mm", ("target_radius_mm",)),
    ("Length of the funnel (pelvis to anastomosis)", "mm", ("funnel_length_mm",)),
    ("Length of the anastomosis", "mm", ("anastomosis_length_mm",)),
    ("Narrowest section radius over the anastomosis after", "mm", ("narrowest_radius_after_mm",)),
    ("Pelvis radius removed (reduction)", "mm", ("pelvis_reduction_mm",)),
    ("Volume before", "mL", ("volume_before_mL",)),
    ("Volume after", "mL", ("volume_after_mL",)),
]


def _record_value(record: Mapping[str, Any], path: Sequence[str]) -> Any:
    for key in path:
        record = record.get(key) if isinstance(record, Mapping) else None
    return record if isinstance(record, (int, float)) and not isinstance(record, bool) else None


def pyeloplasty_section(stages: Mapping[str, StageData]) -> str:
    """The narrowing the virtual pyeloplasty replaced and the funnel it put there (its record),
    '' without a virtual stage; a note when the record was not given."""
    if "virtual" not in stages:
        return ""
    title = '<h2>Virtual pyeloplasty: the narrowing and the funnel</h2>'
    record = stages["virtual"].pyeloplasty
    if record is None:
        return title + '<p class="note">The record of the virtual pyeloplasty (pyeloplasty.json) was not given.</p>'
    rows = "".join(f"<tr><td>{esc(label)}</td><td class=\"unit\">{unit}</td>"
                   f'<td data-pyeloplasty="{esc(path[-1])}" data-value="{"" if v is None else repr(float(v))}">'
                   f"{esc(format_value(v))}</td></tr>"
                   for label, unit, path in _PYELOPLASTY_ROWS for v in [_record_value(record, path)])
    target_from = record.get("target_from")
    source = f" The target radius is {esc(target_from)}." if isinstance(target_from, str) else ""
    return (title + "<p>The virtual post-operative geometry is the pre-operative surface with the narrowest section "
            "below the pelvis (the UPJ, found on the centerline from the pelvis to the ureter) replaced by the "
            "funnel-shaped, wide anastomosis of an Anderson-Hynes dismembered pyeloplasty; the rest of the surface "
            f"is kept.{source} Section radii are those of circles of the same area as the lumen's section.</p>"
            f"<table><thead><tr><th>Quantity</th><th class=\"unit\">Unit</th>"
            f'<th class="stage-virtual">Virtual pyeloplasty</th></tr></thead><tbody>{rows}</tbody></table>')


# ----------------------------------------------------------------------------- metrics, provenance

# (label, unit, scale, keys tried in order): the metrics of `kidmesh evaluate` (kidmesh/metrics.py)
_METRICS: list[tuple[str, str, float, tuple[str, ...]]] = [
    ("Average symmetric surface distance (ASSD)", "mm", 1.0, ("assd_mesh", "assd")),
    ("95th-percentile Hausdorff distance (HD95)", "mm", 1.0, ("hd95_mesh", "hd95")),
    ("Hausdorff distance (largest error)", "mm", 1.0, ("hd_mesh", "hd")),
    ("Mean distance of the reconstructed vertices to the truth (P2SD)", "mm", 1.0, ("p2sd",)),
    ("ASSD to the mask boundary (voxel level)", "mm", 1.0, ("assd_outer",)),
    ("HD95 to the mask boundary (voxel level)", "mm", 1.0, ("hd95_outer",)),
    ("Vertices farther than 3.2 mm from the truth", "%", 100.0, ("fraction_vertices_beyond_3.2mm",)),
    ("Vertices farther than 6.4 mm from the truth", "%", 100.0, ("fraction_vertices_beyond_6.4mm",)),
    ("Dice overlap of the enclosed volumes", "0-1", 1.0, ("dice",)),
    ("Jaccard overlap of the enclosed volumes", "0-1", 1.0, ("jaccard",)),
    ("Self-intersecting face pairs", "\u2013", 1.0, ("n_self_intersecting_pairs",)),
    ("Watertight", "", 1.0, ("watertight",)),
    ("Simulation-ready (all surface checks passed)", "", 1.0, ("simulation_ready",)),
]


def metrics_section(stages: Mapping[str, StageData]) -> str:
    """The reconstruction-accuracy table of the stages with a metrics file, and the full records."""
    title = "<h2>Reconstruction accuracy</h2>"
    have = {s: d.metrics for s, d in stages.items() if d.metrics is not None}
    if not have:
        return title + ("<p class=\"note\">No ground truth was available for this patient, so the accuracy of "
                        "the reconstructed surface is not reported.</p>")
    stages_with = [s for s in STAGES if s in have]
    head = "".join(f'<th class="stage-{s}">{STAGE_TITLES[s]}</th>' for s in stages_with)
    rows = []
    for label, unit, scale, keys in _METRICS:
        values = {s: metric_value(have[s], keys, scale) for s in stages_with}
        if all(v is None for v in values.values()):
            continue
        cells = "".join(f'<td data-stage="{s}" data-metric="{esc(keys[0])}">{esc(format_value(values[s]))}</td>'
                        for s in stages_with)
        rows.append(f"<tr><td>{esc(label)}</td><td class=\"unit\">{unit}</td>{cells}</tr>")
    raw = {s: {k: v for k, v in have[s].items() if k != "provenance"} for s in stages_with}
    table = (f"<table><thead><tr><th>Metric</th><th class=\"unit\">Unit</th>{head}</tr></thead><tbody>"
             f"{''.join(rows)}</tbody></table>" if rows else
             "<p class=\"note\">The metrics file holds none of the known metrics; see the full record below.</p>")
    return (title + "<p>Agreement of the reconstructed surface with the reference (ground-truth) surface: "
            "distances in mm (lower is better), overlaps between 0 and 1 (higher is better).</p>" + table
            + "<details><summary>All reconstruction metrics</summary>"
            f"<pre>{esc(json.dumps(raw, indent=2, default=str))}</pre></details>")


def provenance_section(stages: Mapping[str, StageData], record: Mapping[str, Any]) -> str:
    """Tool version, inputs with their SHA-256, the report's parameters, libraries and the
    provenance of the upstream stages (solver and mesher)."""
    rows = "".join(f"<tr><td>{esc(role)}</td><td><code>{esc(info['path'])}</code></td>"
                   f"<td><code>{esc(info['sha256'])}</code></td></tr>"
                   for role, info in record.get("inputs", {}).items())
    upstream = {s: {"summary": d.summary.get("provenance"), "mesh": None, "mesh_report": d.mesh_report}
                for s, d in stages.items()}
    for s, d in stages.items():
        faces_record = read_json(d.files[f"{s}.faces"], "faces.json")
        upstream[s]["mesh"] = faces_record.get("provenance") if isinstance(faces_record, dict) else None
    meta = (f"kidmesh {esc(record.get('version'))}, commit <code>{esc(record.get('commit') or 'unknown')}</code>, "
            f"created {esc(record.get('created_utc'))}, Python {esc(record.get('python'))}")
    return ("<h2>Provenance</h2><details><summary>Tool version, inputs and their SHA-256 checksums, "
            "parameters</summary>"
            f"<p>{meta}</p><table><thead><tr><th>Input</th><th>Path</th><th>SHA-256</th></tr></thead>"
            f"<tbody>{rows}</tbody></table><h4>Parameters of this report</h4>"
            f"<pre>{esc(json.dumps(record.get('parameters', {}), indent=2))}</pre>"
            f"<h4>Libraries</h4><pre>{esc(json.dumps(record.get('libraries', {}), indent=2))}</pre>"
            f"<h4>Provenance of the upstream stages (solver and mesher)</h4>"
            f"<pre>{esc(json.dumps(upstream, indent=2, default=str))}</pre></details>")
