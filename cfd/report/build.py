"""`build_report`: check every input, read and render every stage, and write the one
self-contained HTML page (the template workflow/report/patient_report.html) atomically."""
from __future__ import annotations

import datetime as _dt
import string
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from cfd.report.figures import RENDER_SIZE, render_stage_images
from cfd.report.html_parts import esc, findings, image_pair, lead, methods, metrics_section, provenance_section, \
    pyeloplasty_section, summary_table
from cfd.report.inputs import STAGE_TITLES, STAGES, StageInputs, SweepEntry, check_stage_inputs, load_stage, \
    read_sweep_summaries
from cfd.report.quantities import format_value, stage_quantities
from cfd.report.sweep_sections import flow_section, mesh_section, viscosity_section
from cfd.report.uncertainty_section import uncertainty_section
from cfd.report.viewer import viewer_section
from foundation.atomic import write_text_atomic
from foundation.errors import EnvironmentFailure, InputError
from foundation.provenance import provenance

TEMPLATE = Path(__file__).resolve().parents[2] / "workflow" / "report" / "patient_report.html"


def build_report(patient: str, stages: Mapping[str, StageInputs], sweeps: Sequence[SweepEntry] = (),
                 out_html: str | Path = "report.html", *, render_size: tuple[int, int] = RENDER_SIZE,
                 template: str | Path | None = None) -> Path:
    """Write the self-contained HTML report of one patient atomically; returns its path.

    stages: {'pre': StageInputs, 'post': StageInputs}, optionally 'virtual' (the virtual post of
    `kidmesh pyeloplasty`, shown between them; one stage alone gives a one-column report).
    Every required file is checked before any work; InputError names what is wrong."""
    _check_request(patient, stages, sweeps)
    sweep_summaries = read_sweep_summaries(sweeps)
    template_path = Path(template) if template is not None else TEMPLATE
    if not template_path.is_file():
        raise EnvironmentFailure("the report template is missing from the installation", template_path)
    data = {name: load_stage(name, stages[name]) for name in STAGES if name in stages}
    quantities = {name: stage_quantities(d) for name, d in data.items()}
    images, notes = render_stage_images(data, render_size)
    visc = viscosity_section(data, sweeps, sweep_summaries)
    flow_html, curves = flow_section(data, sweeps, sweep_summaries)
    mesh_html = mesh_section(data, sweeps, sweep_summaries)
    inputs = {role: path for d in data.values() for role, path in d.files.items()}
    inputs.update({f"sweep.{e.kind}.{e.stage}.{e.value:g}": e.summary for e in sweeps})
    record = provenance(inputs=inputs, parameters={
        "patient": patient, "stages": {s: {k: (str(v) if v is not None else None) for k, v in vars(i).items()}
                                       for s, i in stages.items()},
        "sweeps": [{"kind": e.kind, "stage": e.stage, "value": e.value, "summary": str(e.summary),
                    "cells": e.cells} for e in sweeps],
        "render_size": list(render_size)})
    body = [lead(quantities), findings(quantities, curves),
            "<h2>Summary</h2>", summary_table(quantities), uncertainty_section(data, curves), pyeloplasty_section(data),
            *_image_sections(images, notes), viewer_section(data, notes),
            "<h2>Sensitivity and verification</h2>", visc, flow_html, mesh_html,
            metrics_section(data), methods(data, quantities, notes), provenance_section(data, record)]
    model = ", ".join(sorted({str(q.get("model")) for q in quantities.values()}))
    created = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    subtitle = (f"{' vs '.join(STAGE_TITLES[s] for s in data)} &middot; model: {esc(model)} &middot; "
                f"generated {created} by kidmesh {esc(record.get('version'))}")
    footer = ("Research software (KidMesh). Not a medical device: the figures support, and do not replace, "
              "clinical judgement.")
    try:
        page = string.Template(template_path.read_text(encoding="utf-8")).substitute(
            patient=esc(patient), subtitle=subtitle, body="\n".join(body), footer=footer)
    except (KeyError, ValueError) as err:
        raise EnvironmentFailure(f"the report template is malformed ({err})", template_path) from None
    out_html = Path(out_html)
    write_text_atomic(out_html, page)
    return out_html


def _check_request(patient: str, stages: Mapping[str, StageInputs], sweeps: Sequence[SweepEntry]) -> None:
    """Fail fast on an unsafe patient id, unknown stages, a missing stage file or sweep summary."""
    if not patient or any(c in patient for c in "/\\<>&\"'"):
        raise InputError(f"patient id {patient!r} is empty or contains unsafe characters")
    unknown = set(stages) - set(STAGES)
    if unknown or not stages:
        raise InputError(f"stages must be among {', '.join(STAGES)}; got {', '.join(sorted(stages)) or 'none'}")
    for name in STAGES:
        if name in stages:
            check_stage_inputs(name, stages[name])
    for entry in sweeps:
        if not Path(entry.summary).is_file():
            raise InputError(f"missing summary of the {entry.kind} sweep ({entry.stage}, value {entry.value})",
                             entry.summary)
        if entry.stage not in stages:
            raise InputError(f"{entry.kind} sweep entry for stage '{entry.stage}', which has no results",
                             entry.summary)


def _image_sections(images: Mapping[str, Mapping[str, bytes]], notes: Mapping[str, Any]) -> list[str]:
    """The HTML of the rendered sections: geometry, streamlines, WSS, wall pressure, cross-sections."""
    sections_caption = ""
    if notes["sections"]:
        sections_caption = "Sections: " + "; ".join(
            f"{STAGE_TITLES[s]}: " + ", ".join(f"{x.label} {format_value(x.area_mm2)} mm\u00b2" for x in secs)
            for s, secs in notes["sections"].items()) + "."
    # the images share their ranges: "both" for a pre / post pair, "all three" with the virtual post
    every = {2: "both images", 3: "all three images"}.get(len(images), "the image")
    return [
        "<h2>Geometry</h2>",
        image_pair(images, "geometry", "reconstructed collecting system",
                   "Reconstructed surface; blue: inlets (calyceal openings), green: outlet (UPJ / ureter); the "
                   "discs mark the small, medium and large cross-sections. Oblique anterior view from above. "
                   + sections_caption),
        "<h2>Flow: streamlines</h2>",
        image_pair(images, "streamlines", "velocity streamlines",
                   "Paths of urine particles released at the inlets, coloured by speed (log scale, same range "
                   f"{format_value(notes['speed_range_m_s'][0])} to {format_value(notes['speed_range_m_s'][1])} "
                   f"m/s in {every})."),
        "<h2>Wall shear stress</h2>",
        image_pair(images, "wss", "wall shear stress magnitude",
                   f"WSS magnitude on the wall, log colour scale {format_value(notes['wss_range_Pa'][0])} to "
                   f"{format_value(notes['wss_range_Pa'][1])} Pa (99th percentile) in {every}."),
        "<h2>Wall pressure</h2>",
        image_pair(images, "pressure", "pressure on the wall",
                   f"Pressure relative to the outlet, {format_value(notes['pressure_range_Pa'][0])} to "
                   f"{format_value(notes['pressure_range_Pa'][1])} Pa in {every}."),
        "<h2>Cross-sections: small (UPJ), medium, large</h2>",
        image_pair(images, "sections_velocity", "speed on the three cross-sections",
                   "Speed on each section, looking downstream; each section type has the same scale and colour "
                   "range before and after surgery.", wide=True),
        image_pair(images, "sections_pressure", "pressure on the three cross-sections",
                   "Pressure on each section (Pa, relative to the outlet).", wide=True),
    ]
