"""The sensitivity and verification sections of the report (HTML): the viscosity sweep, the
pressure-flow curve (a virtual Whitaker test) and the mesh-convergence study (GCI).

Each takes the loaded stages, the sweep entries and their summaries ({summary path: record});
a study that was not given becomes a one-line note.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

from cfd import sweeps as sw
from cfd.report.figures import pressure_flow_plot, viscosity_plot
from cfd.report.html_parts import esc, figure
from cfd.report.inputs import STAGE_TITLES, STAGES, StageData, SweepEntry
from cfd.report.quantities import format_change, format_value, pressure_flow_curves, viscosity_sweep_rows

_VISCOSITY_INTRO = (
    "<p>Urine viscosity varies between patients and with temperature and composition. Each "
    "simulation was repeated with the viscosity changed (here by the amounts in the table) at the "
    "same inflow. For Stokes flow with a prescribed inflow, the velocity field does not depend on "
    "viscosity at all, while pressure and wall shear stress are exactly proportional to it: a +10 % "
    "viscosity gives +10 % pressure drop and WSS and 0 % velocity change. The dashed lines show this "
    "prediction; departures from it come from inertia (Navier-Stokes) or numerical error. (The paper "
    "reports an average deviation below 3.5 % for &plusmn;10 %; with the physics above that can only "
    "describe the velocity field, not the pressure.)</p>")

_WHITAKER_TEXT = (
    "<p>The Whitaker test perfuses the renal pelvis at 10 mL/min and reads the pressure in the pelvis "
    "relative to the bladder: below 15 cmH\u2082O is classically read as unobstructed, above 22 "
    "cmH\u2082O as obstructed, in between as equivocal (Whitaker RH, Br J Urol 1973;45:15-22). The "
    "simulated pressure drop at 10 mL/min is the model's analogue. It is a relative pressure between "
    "the inlets and the outlet of the meshed geometry only: it excludes the bladder pressure, the "
    "ureter below the outlet, the compliance and peristalsis of the wall, so it is lower than a "
    "measured Whitaker pressure and the bands are shown for orientation, not diagnosis. At 10 mL/min "
    "the flow in a narrow UPJ is no longer purely viscous (Reynolds number above 1), so the curve is "
    "fitted as a viscous term a\u00b7Q plus an inertial term b\u00b7Q\u00b2.")

_STOKES_FLOW_WARNING = (
    " <b>These runs used the Stokes model</b>, which has no inertia: the curve is then a straight "
    "line (b = 0) and underestimates the pressure drop at high flow where the Reynolds number "
    "exceeds 1; run the flow sweep with Navier-Stokes for a quantitative Whitaker analogue.")

_GCI_TEXT = (
    "<p>The pressure drop was computed on three meshes of decreasing cell size. Roache's grid "
    "convergence index (GCI, safety factor 1.25; the procedure of Celik et al., J Fluids Eng 2008) "
    "estimates the remaining discretisation error of the finest mesh from the observed order of "
    "convergence p; a GCI of a few percent means the reported numbers do not depend on the mesh. The "
    "cell size is the target edge length, or N<sup>-1/3</sup> from the tetrahedron count N when known."
    "</p>")


def viscosity_section(stages: Mapping[str, StageData], entries: Sequence[SweepEntry],
                      summaries: Mapping[Path, dict]) -> str:
    """The viscosity sweep: deviation of each quantity from the reference versus the Stokes
    prediction, as a plot and a table."""
    chosen = [e for e in entries if e.kind == "viscosity"]
    if not chosen:
        return "<h3>Viscosity sweep</h3><p class=\"note\">No viscosity sweep was given: section omitted.</p>"
    evaluated = viscosity_sweep_rows(stages, chosen, summaries)
    if not evaluated:
        return ("<h3>Viscosity sweep</h3><p class=\"note\">The viscosity sweep could not be evaluated: the "
                "reference viscosity is not recorded in summary.json.</p>")
    rows_by_stage = {s: found for s, found in evaluated.items() if found[1]}
    alone = "".join(f'<p class="note" data-stage="{s}" data-absent="viscosity">{STAGE_TITLES[s]}: only the reference '
                    f"viscosity ({format_value(ref)} Pa\u00b7s) was computed, so there is no other viscosity to "
                    "compare with.</p>" for s, (ref, rows) in evaluated.items() if not rows)
    if not rows_by_stage:
        return "<h3>Viscosity sweep</h3>" + alone
    names = list(sw.SWEEP_QUANTITIES)
    plot = viscosity_plot(rows_by_stage)
    head = "".join(f"<th>{esc(n)}</th>" for n in names)
    body = []
    for s, (ref, rows) in rows_by_stage.items():
        for r in rows:
            cells = "".join(f'<td data-stage="{s}" data-sweep="viscosity" data-quantity="{esc(n)}" '
                            f'data-value="{"" if r.deviation[n] is None else repr(100 * r.deviation[n])}">'
                            f"{format_change(None if r.deviation[n] is None else 100 * r.deviation[n])}"
                            f"<br><span class=\"note\">Stokes {format_change(100 * r.stokes_prediction[n])}</span></td>"
                            for n in names)
            body.append(f'<tr><td class="stage-{s}">{STAGE_TITLES[s]}</td><td>{format_value(r.viscosity_Pa_s)} '
                        f"({format_change(100 * r.relative_change_viscosity)} vs {format_value(ref)})</td>{cells}</tr>")
    table = (f"<table><thead><tr><th>Stage</th><th>Viscosity (Pa\u00b7s)</th>{head}</tr></thead>"
             f"<tbody>{''.join(body)}</tbody></table>")
    return ("<h3>Viscosity sweep</h3>" + _VISCOSITY_INTRO
            + figure(plot, "deviation versus viscosity change", "Relative deviation of each quantity versus "
                     "the reference viscosity; solid: pre-operative, "
                     + ("dashed: virtual post (pyeloplasty), " if "virtual" in rows_by_stage else "")
                     + "dotted: post-operative.", "plot") + table + alone)


def flow_section(stages: Mapping[str, StageData], entries: Sequence[SweepEntry],
                 summaries: Mapping[Path, dict]) -> tuple[str, dict]:
    """The pressure-flow curve (a virtual Whitaker test). Returns (html, {stage: curve})."""
    chosen = [e for e in entries if e.kind == "flow"]
    if not chosen:
        return ("<h3>Pressure-flow curve (virtual Whitaker test)</h3><p class=\"note\">No flow-rate sweep was "
                "given: section omitted.</p>", {})
    curves = pressure_flow_curves(stages, chosen, summaries)
    plot = pressure_flow_plot(curves)
    rows = []
    for s, c in curves.items():
        cls = sw.whitaker_class(c.dp_at_whitaker_cmH2O)
        for q, p in zip(c.flow_ml_min, c.dp_cmH2O):
            rows.append(f'<tr><td class="stage-{s}">{STAGE_TITLES[s]}</td><td>{format_value(q)}</td>'
                        f'<td data-stage="{s}" data-sweep="flow" data-flow="{q!r}" data-value="{p * sw.CMH2O_PA!r}">'
                        f"{format_value(p * sw.CMH2O_PA)}</td><td>{format_value(p)}</td><td></td></tr>")
        how = "computed" if any(math.isclose(q, sw.WHITAKER_FLOW_ML_MIN) for q in c.flow_ml_min) else (
            "interpolated from the fit" if c.whitaker_interpolated else "extrapolated from the fit")
        rows.append(f'<tr><td class="stage-{s}"><b>{STAGE_TITLES[s]}</b></td><td><b>10 (Whitaker)</b></td>'
                    f"<td>{format_value(c.dp_at_whitaker_cmH2O * sw.CMH2O_PA)}</td>"
                    f'<td data-stage="{s}" data-whitaker="{c.dp_at_whitaker_cmH2O!r}"><b>'
                    f"{format_value(c.dp_at_whitaker_cmH2O)}</b></td>"
                    f'<td><span class="badge {cls}">{cls}</span> <span class="note">{how}'
                    f'{", " + c.flow_model if c.flow_model else ""}</span></td></tr>')
    table = ("<table><thead><tr><th>Stage</th><th>Inflow (mL/min)</th><th>Pressure drop (Pa)</th>"
             "<th>Pressure drop (cmH\u2082O)</th><th>Whitaker reading</th></tr></thead>"
             f"<tbody>{''.join(rows)}</tbody></table>")
    text = _WHITAKER_TEXT
    models = {str(summaries[Path(e.summary)].get("model", "")).lower() for e in chosen}
    if models == {"stokes"}:
        text += _STOKES_FLOW_WARNING
    text += "</p>" + _few_inflows_notes(curves) + _mixed_models_note(stages, chosen, summaries)
    return ("<h3>Pressure-flow curve (virtual Whitaker test)</h3>" + text
            + figure(plot, "pressure drop versus inflow with Whitaker bands", "Pressure drop versus inflow; "
                     "shaded: Whitaker's bands at 10 mL/min (dotted line).", "plot") + table, curves)


def _few_inflows_notes(curves: Mapping[str, sw.PressureFlowCurve]) -> str:
    """What one or two inflows can say: a line through the origin, or a fit with no residual."""
    notes = []
    for s, c in curves.items():
        flows = ", ".join(format_value(q) for q in c.flow_ml_min)
        if len(c.flow_ml_min) == 1:
            notes.append(f'<p class="note" data-stage="{s}" data-flow-points="1">{STAGE_TITLES[s]}: one inflow only '
                         f"({flows} mL/min), so there is no curve: the line through the origin and that point is a "
                         "pure resistance (exact for Stokes flow), and the value at 10 mL/min extrapolates it with "
                         "no inertia.</p>")
        elif len(c.flow_ml_min) == 2:
            notes.append(f'<p class="note" data-stage="{s}" data-flow-points="2">{STAGE_TITLES[s]}: two inflows only '
                         f"({flows} mL/min): the fit a\u00b7Q + b\u00b7Q\u00b2 passes through both exactly, so "
                         "nothing checks its form.</p>")
    return "".join(notes)


def _mixed_models_note(stages: Mapping[str, StageData], chosen: Sequence[SweepEntry],
                       summaries: Mapping[Path, dict]) -> str:
    """A note per stage whose curve joins points of different flow models."""
    notes = []
    for s in STAGES:
        by_model: dict[str, list[float]] = {}
        for e in chosen:
            if e.stage == s:
                by_model.setdefault(str(summaries[Path(e.summary)].get("model", "n/a")), []).append(e.value)
        base_q = sw.inflow_ml_min(stages[s].summary) if s in stages else None
        if s in stages and base_q is not None and not any(math.isclose(base_q, q, rel_tol=1e-6)
                                                          for qs in by_model.values() for q in qs):
            by_model.setdefault(str(stages[s].summary.get("model", "n/a")), []).append(base_q)
        if len(by_model) > 1:
            parts = "; ".join(f"{esc(m)} at {', '.join(format_value(q) for q in sorted(qs))} mL/min"
                              for m, qs in sorted(by_model.items()))
            notes.append(f'<p class="note" data-stage="{s}" data-mixed-models="1">{STAGE_TITLES[s]}: the points of '
                         f"this curve come from different flow models ({parts}).</p>")
    return "".join(notes)


def mesh_section(stages: Mapping[str, StageData], entries: Sequence[SweepEntry],
                 summaries: Mapping[Path, dict]) -> str:
    """The mesh-convergence study per stage: the meshes' pressure drops and the GCI of the three finest."""
    chosen = [e for e in entries if e.kind == "mesh"]
    title = "<h3>Mesh convergence (grid convergence index)</h3>"
    if not chosen:
        return title + "<p class=\"note\">No mesh-convergence study was given: section omitted.</p>"
    counts = [sum(e.stage == s for e in chosen) for s in STAGES]
    parts = [title, _GCI_TEXT if max(counts) >= 3 else ""]
    for s in STAGES:
        cases = sorted((e for e in chosen if e.stage == s), key=lambda e: e.value)
        if not cases:
            continue
        values = [sw.summary_value(summaries[Path(e.summary)], "pressure_drop_Pa") for e in cases]
        use_cells = all(e.cells for e in cases)
        h = list(sw.representative_h_from_cells([e.cells for e in cases])) if use_cells else [e.value for e in cases]
        rows = "".join(f"<tr><td>{format_value(e.value)}</td><td>{format_value(e.cells)}</td>"
                       f"<td>{format_value(v)}</td></tr>" for e, v in zip(cases, values))
        parts.append(f'<h4 class="stage-{s}">{STAGE_TITLES[s]}</h4><table><thead><tr><th>Target edge (mm)</th>'
                     f"<th>Tetrahedra</th><th>Pressure drop (Pa)</th></tr></thead><tbody>{rows}</tbody></table>")
        if len(cases) < 3:
            parts.append(_too_few_meshes(s, cases, h, values))
            continue
        finest = sorted(range(len(cases)), key=lambda i: h[i])[:3]
        if len(cases) > 3:
            parts.append(f'<p class="note">{len(cases)} meshes given: the GCI uses the three finest.</p>')
        try:
            g = sw.grid_convergence_index([h[i] for i in finest], [values[i] for i in finest])
        except ValueError as err:
            parts.append(f'<p class="note">GCI not defined: {esc(err)}.</p>')
            continue
        parts.append(_gci_table(s, g))
    return "".join(parts)


def _too_few_meshes(stage: str, cases: Sequence[SweepEntry], h: Sequence[float],
                    values: Sequence[float | None]) -> str:
    """What one mesh (nothing) or two meshes (the relative change between them) can say: no GCI."""
    if len(cases) == 1:
        return (f'<p class="note" data-stage="{stage}" data-absent="gci">One mesh only (target edge '
                f"{format_value(cases[0].value)} mm): no convergence study is possible, so no grid convergence "
                "index is given (it needs three meshes).</p>")
    fine, coarse = sorted(range(2), key=lambda i: h[i])
    change = sw.relative_deviation(values[fine], values[coarse])
    return (f'<p class="note" data-stage="{stage}" data-absent="gci">Two meshes: the pressure drop changes by '
            f'<span data-stage="{stage}" data-mesh-change="{"" if change is None else repr(100 * change)}">'
            f"{format_change(None if change is None else 100 * change)}</span> from the coarser (target edge "
            f"{format_value(cases[coarse].value)} mm) to the finer mesh ({format_value(cases[fine].value)} mm). Two "
            "meshes cannot show the order of convergence, so this change is not an error bound and no grid "
            "convergence index is given (it needs three meshes).</p>")


def _gci_table(stage: str, g: sw.GCIResult) -> str:
    """The GCI result of one stage (`sw.grid_convergence_index`) as a table."""
    warn = "" if g.convergence == "monotonic" else (
        f' <span class="badge equivocal">{g.convergence}</span> the GCI is not a reliable error bound here.')
    return (f'<table><tbody><tr><td>Refinement ratios r21, r32</td><td>{format_value(g.r21)}, {format_value(g.r32)}'
            f'</td></tr><tr><td>Observed order p</td><td data-stage="{stage}" data-gci="order">{format_value(g.order)}'
            f"</td></tr><tr><td>Richardson-extrapolated pressure drop (Pa)</td><td>{format_value(g.extrapolated)}"
            f'</td></tr><tr><td>GCI of the finest mesh</td><td data-stage="{stage}" data-gci="fine" '
            f'data-value="{100 * g.gci_fine!r}">{100 * g.gci_fine:.2f} %</td></tr>'
            f"<tr><td>Asymptotic-range check GCI32 / (r21<sup>p</sup> GCI21) (about 1)</td>"
            f"<td>{format_value(g.asymptotic_ratio)}</td></tr>"
            f"<tr><td>Convergence</td><td>{g.convergence}{warn}</td></tr></tbody></table>")
