"""The per-patient urodynamic report: one self-contained HTML file, pre- versus post-operative.

    build_report(patient, {"pre": StageInputs(...), "post": StageInputs(...)}, sweeps, out_html)

Per stage it reads (DESIGN.md section 3): RESDIR/result.vtu (mm; point data Velocity m/s,
Pressure Pa, VelocityMagnitude), RESDIR/wall.vtp (WSS Pa, WSS_magnitude, Pressure),
RESDIR/summary.json, MESHDIR/faces.json (or, for a SimVascular folder without one, the
RESDIR/faces.json the solve wrote; + optional MESHDIR/mesh_report.json and
MESHDIR/mesh-surfaces/<face>.vtp for the caps), optionally the reconstructed surface and the
reconstruction metrics JSON. Sweeps are `SweepEntry(kind, stage, value, summary)` records:
kind 'viscosity' (value in Pa.s), 'flow' (inflow in mL/min) or 'mesh' (target edge length in
mm; optional cell count). Missing required inputs raise InputError naming the file; missing
optional parts are left out of the report with a note. The HTML embeds every image as a
base64 PNG data URI, its CSS inline, and an interactive 3-D view per stage (its data and the
viewer's one inline script): no external request, no server. Written atomically.

Modules, each importing only those above it: `inputs` (stage files, sweep entries),
`quantities` (the numbers and their formatting), `figures` (renderings and sweep plots),
`html_parts` (tables, cards, text, metrics, provenance), `sweep_sections` (the sensitivity
studies' HTML), `viewer` (the 3-D views), `build` (`build_report`).
"""
from cfd.report.build import build_report
from cfd.report.inputs import StageInputs, SweepEntry, parse_sweep_spec, read_sweep_manifest
from cfd.report.quantities import format_change, format_value, metric_value, relative_change_pct

__all__ = ["StageInputs", "SweepEntry", "build_report", "format_change", "format_value", "metric_value",
           "parse_sweep_spec", "read_sweep_manifest", "relative_change_pct"]
