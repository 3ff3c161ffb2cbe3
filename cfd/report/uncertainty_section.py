"""The report's uncertainty section (HTML): each stage's numbers as median [5 %, 95 %] over the
ensemble of `kidmesh uncertainty` (band.json) beside the base value, and the Whitaker class as a
count ("obstructed in k of K"). Cells carry data-stage, data-key and data-band (median, p5, p95)
so that tests and scripts can read them back.
"""
from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from cfd import sweeps as sw
from cfd.report.html_parts import esc
from cfd.report.inputs import STAGE_TITLES, STAGES, StageData
from cfd.report.quantities import format_value

# (band key, label, unit)
_ROWS = [("pressure_drop_Pa", "Pressure drop, inlets to outlet", "Pa"),
         ("pressure_drop_cmH2O", "Pressure drop, inlets to outlet", "cmH\u2082O"),
         ("resistance_Pa_s_per_mL", "Hydraulic resistance", "Pa\u00b7s/mL"),
         ("wss_mean_Pa", "Mean WSS (area-weighted)", "Pa"),
         ("wss_p99_Pa", "99th-percentile WSS", "Pa"),
         ("wss_max_Pa", "Peak WSS", "Pa")]

_INTRO = ("<p>How far to trust each number: the reconstructed surface was moved along its normals by {k} "
          "smooth random fields (wavelengths 10-40 mm) of RMS {sigma} mm (uncertainty.sigma_mm: an assumed "
          "reconstruction error, not yet calibrated against known surfaces), "
          "each sample checked (closed, genus 0, no self-intersection), {carried} and solved with Stokes flow "
          "at the same inflow and viscosity. Values: median [5 %, 95 %] over the "
          "samples. The discretisation error is the mesh study's grid convergence index (section "
          "<i>Mesh convergence</i>), beside this band, not part of it.</p>")
_MOVED = ("carried to the mesh of the base solve by moving its nodes (the same tetrahedra and the same inlet and "
          "outlet caps, so the band holds no mesher noise)")
_REMESHED = ("capped at the same inlets and outlet, meshed at {edge} mm; each sample's number is the base number "
             "times its ratio to the unperturbed surface on the same coarse mesh, so the band shows the geometry's "
             "uncertainty, not the coarse mesh's error,")


def _band_cell(stage: str, key: str, q: Mapping[str, Any] | None) -> str:
    if not q:
        return f'<td data-stage="{stage}" data-key="{esc(key)}">n/a</td>'
    return (f'<td data-stage="{stage}" data-key="{esc(key)}" data-band="{q["median"]!r},{q["p5"]!r},{q["p95"]!r}">'
            f'{esc(format_value(q["median"]))} [{esc(format_value(q["p5"]))}, {esc(format_value(q["p95"]))}]</td>')


def whitaker_reading(band: Mapping[str, Any], curve: sw.PressureFlowCurve | None) -> tuple[str, dict[str, int], int]:
    """(base class, {class: count}, K) at 10 mL/min: the report's pressure-flow curve scaled by each
    sample's pressure-drop ratio when the stage has one, else band.json's Stokes reading."""
    w = band.get("whitaker") or {}
    if curve is not None and band.get("quantities", {}).get("pressure_drop_Pa", {}).get("base"):
        q = band["quantities"]["pressure_drop_Pa"]
        at_10 = [curve.dp_at_whitaker_cmH2O * v / q["base"] for v in q["samples"]]
        counts = {c: sum(sw.whitaker_class(x) == c for x in at_10) for c in ("unobstructed", "equivocal", "obstructed")}
        return sw.whitaker_class(curve.dp_at_whitaker_cmH2O), counts, len(at_10)
    return str(w.get("base_class", "n/a")), dict(w.get("counts") or {}), int(w.get("of") or 0)


def uncertainty_section(stages: Mapping[str, StageData], curves: Mapping[str, sw.PressureFlowCurve]) -> str:
    """The section, '' when no stage has a band."""
    have = [s for s in STAGES if s in stages and stages[s].uncertainty is not None]
    if not have:
        return ""
    records = {s: stages[s].uncertainty for s in have}
    options = records[have[0]].get("options", {})
    head = "".join(f'<th class="stage-{s}">{STAGE_TITLES[s]}: base</th><th class="stage-{s}">median [5 %, 95 %]</th>'
                   for s in have)
    rows = []
    for key, label, unit in _ROWS:
        cells = []
        for s in have:
            q = records[s]["band"]["quantities"].get(key)
            cells.append(f"<td>{esc(format_value(q['base'] if q else None))}</td>" + _band_cell(s, key, q))
        rows.append(f"<tr><td>{esc(label)}</td><td class=\"unit\">{unit}</td>{''.join(cells)}</tr>")
    cells = []
    for s in have:
        base_class, counts, k = whitaker_reading(records[s]["band"], curves.get(s))
        cells.append(f'<td><span class="badge {esc(base_class)}">{esc(base_class)}</span></td>'
                     f'<td data-stage="{s}" data-whitaker-obstructed="{counts.get("obstructed", 0)}" '
                     f'data-whitaker-of="{k}">obstructed in {counts.get("obstructed", 0)} of {k} '
                     f'(equivocal {counts.get("equivocal", 0)}, unobstructed {counts.get("unobstructed", 0)})</td>')
    rows.append(f"<tr><td>Virtual Whitaker class at 10 mL/min</td><td class=\"unit\"></td>{''.join(cells)}</tr>")
    edge = options.get("edge_mm")
    carried = _MOVED if edge is None else _REMESHED.format(edge=esc(format_value(edge)))
    intro = _INTRO.format(k=esc(options.get("samples", "K")), sigma=esc(format_value(options.get("sigma_mm"))),
                          carried=carried)
    return ("<h2>Uncertainty band (geometry)</h2>" + intro
            + f"<table class=\"summary\"><thead><tr><th>Quantity</th><th class=\"unit\">Unit</th>{head}</tr></thead>"
            f"<tbody>{''.join(rows)}</tbody></table>")
