"""`kidmesh report`: the per-patient urodynamic report (HTML), or the cohort summary.

Per patient (pre- versus post-operative, or one stage alone; the sweeps are optional, each may
be repeated):

    kidmesh report --patient P001 \\
        --pre-results RESDIR --pre-mesh MESHDIR [--pre-surface SURF.vtp] [--pre-metrics metrics.json] \\
        --post-results RESDIR --post-mesh MESHDIR [--post-surface SURF.vtp] [--post-metrics metrics.json] \\
        [--virtual-results RESDIR --virtual-mesh MESHDIR [--virtual-surface SURF.vtp] \\
         [--virtual-pyeloplasty pyeloplasty.json]] \\
        [--sweep kind=viscosity,stage=pre,value=0.0018,summary=RES/summary.json ...] \\
        [--sweep kind=flow,stage=post,value=10,summary=RES/summary.json ...] \\
        [--sweep kind=mesh,stage=pre,value=0.6,summary=RES/summary.json,mesh=MESHDIR ...] \\
        [--sweeps manifest.json] -o REPORT.html

    Each stage may also take --STAGE-uncertainty band.json (`kidmesh uncertainty`): its numbers are then
    shown as median [5 %, 95 %] and its Whitaker class as a count of the samples.
    RESDIR holds result.vtu, wall.vtp, summary.json (`kidmesh solve`); MESHDIR holds faces.json
    (`kidmesh mesh`). A sweep entry names its kind (viscosity: value in Pa.s; flow: inflow in
    mL/min; mesh: target edge length in mm, with the mesh directory (`mesh=`) or its tetrahedron
    count (`cells=`) so that the refinement ratio comes from the cell counts), its stage (pre,
    virtual or post) and its summary.json. The virtual stage is the virtual post-operative
    geometry of `kidmesh pyeloplasty` (its --json record gives the narrowing it replaced). Paths
    must not contain commas; a manifest avoids that: a JSON list of objects with the same keys
    (relative paths are relative to the manifest's folder).
    The base results (--pre-results, --post-results) serve as the reference of the viscosity
    sweep and as one point of the flow sweep; they need not be repeated as sweep entries.

Cohort summary (one row per patient; status ok / failed with the reason / incomplete):

    kidmesh report --cohort --summary P001:pre:RES/summary.json --summary P001:post:RES/summary.json ... \\
        [--failure failed.json ...] [--link P001:P001/report.html ...] -o cohort.tsv [--html cohort.html]

    A failure file holds one record {patient, stage, rule, reason} or a list of them (the
    workflow writes one when a stage fails). --link adds a link to each patient's report in the
    HTML table (relative to the HTML file).

Exit codes: 0 written; 2 a missing or malformed input (the message names it); 4 output not writable.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from foundation.errors import InputError

# measured pre, virtual post (kidmesh pyeloplasty), measured post: cfd.report.inputs.STAGES, named
# here because `kidmesh --help` must not import the report package (VTK)
_STAGES = ("pre", "virtual", "post")


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "report", help="per-patient urodynamic HTML report (pre vs post), or the cohort summary",
        description="Write a self-contained HTML report of one patient's flow results, pre- versus "
                    "post-operative, with sweeps (viscosity, flow rate / virtual Whitaker test, mesh "
                    "convergence); or, with --cohort, a TSV + HTML summary across patients.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Sweep entries: kind=viscosity|flow|mesh,stage=pre|virtual|post,value=NUMBER,summary=PATH"
               "[,mesh=MESHDIR|,cells=N]. See the module documentation (kidmesh/cli/report.py).")
    p.add_argument("--patient", help="patient id (shown in the report)")
    for stage in _STAGES:
        what = {"pre": "pre-operative", "virtual": "virtual post-operative (kidmesh pyeloplasty)",
                "post": "post-operative"}[stage]
        p.add_argument(f"--{stage}-results", type=Path, metavar="RESDIR",
                       help=f"{what} results folder of `kidmesh solve`")
        p.add_argument(f"--{stage}-mesh", type=Path, metavar="MESHDIR",
                       help=f"{what} mesh directory of `kidmesh mesh`")
        p.add_argument(f"--{stage}-surface", type=Path, metavar="SURF",
                       help=f"{what} surface (optional; else the wall is shown)")
        p.add_argument(f"--{stage}-metrics", type=Path, metavar="JSON",
                       help=f"{what} reconstruction metrics against truth (optional)")
        p.add_argument(f"--{stage}-uncertainty", type=Path, metavar="JSON",
                       help=f"{what} uncertainty band (band.json of `kidmesh uncertainty`, optional)")
    p.add_argument("--virtual-pyeloplasty", type=Path, metavar="JSON",
                   help="the record of `kidmesh pyeloplasty --json` (the narrowing before, the target radius, "
                        "the funnel), shown beside the virtual stage (optional)")
    p.add_argument("--sweep", action="append", default=[], metavar="SPEC",
                   help="one sweep case: kind=...,stage=...,value=...,summary=... (repeatable)")
    p.add_argument("--sweeps", type=Path, metavar="MANIFEST", help="JSON list of sweep cases")
    p.add_argument("--cohort", action="store_true", help="write the cohort summary instead")
    p.add_argument("--summary", action="append", default=[], metavar="PATIENT:STAGE:PATH",
                   help="(cohort) a stage's summary.json, STAGE pre, post or virtual (repeatable)")
    p.add_argument("--failure", action="append", default=[], type=Path, metavar="JSON",
                   help="(cohort) a failure record file (repeatable)")
    p.add_argument("--link", action="append", default=[], metavar="PATIENT:PATH",
                   help="(cohort) link to a patient's report from the HTML table (repeatable)")
    p.add_argument("--html", type=Path, help="(cohort) also write this HTML table")
    p.add_argument("-o", "--output", type=Path, required=True,
                   help="REPORT.html (patient) or cohort.tsv (--cohort)")
    return p


def _split(spec: str, n: int, what: str) -> list[str]:
    parts = spec.split(":", n - 1)
    if len(parts) != n or not all(parts):
        raise InputError(f"--{what} {spec!r}: expected {'PATIENT:STAGE:PATH' if n == 3 else 'PATIENT:PATH'}")
    return parts


def _run_cohort(args: argparse.Namespace) -> int:
    from cfd.cohort import cohort_rows, read_failures, write_cohort

    if not args.summary and not args.failure:
        raise InputError("--cohort needs at least one --summary or --failure")
    summaries = [tuple(_split(s, 3, "summary")) for s in args.summary]
    links = dict(_split(s, 2, "link") for s in args.link)
    rows = cohort_rows([(p, st, Path(path)) for p, st, path in summaries], read_failures(args.failure))
    write_cohort(rows, args.output, args.html, links=links)
    print(f"cohort summary: {len(rows)} patient(s) -> {args.output}"
          + (f" and {args.html}" if args.html else ""))
    return 0


def run(args: argparse.Namespace) -> int:
    if args.cohort:
        return _run_cohort(args)
    from cfd.report import StageInputs, build_report, parse_sweep_spec, read_sweep_manifest

    if not args.patient:
        raise InputError("--patient is required (or use --cohort)")
    stages = {}
    for stage in _STAGES:
        res, mesh = getattr(args, f"{stage}_results"), getattr(args, f"{stage}_mesh")
        names = ("results", "mesh", "surface", "metrics", "uncertainty") + (("pyeloplasty",) if stage == "virtual" else ())
        given = [name for name in names if getattr(args, f"{stage}_{name}")]
        if not given:
            continue
        if res is None or mesh is None:
            raise InputError(f"--{stage}-results and --{stage}-mesh go together (given: "
                             f"{', '.join(f'--{stage}-{g}' for g in given)})")
        stages[stage] = StageInputs(res, mesh, getattr(args, f"{stage}_surface"), getattr(args, f"{stage}_metrics"),
                                    getattr(args, f"{stage}_pyeloplasty", None), getattr(args, f"{stage}_uncertainty"))
    if not stages:
        raise InputError("give --pre-results and --pre-mesh, --post-results and --post-mesh, or both")
    sweeps = [parse_sweep_spec(s) for s in args.sweep]
    if args.sweeps is not None:
        sweeps += read_sweep_manifest(args.sweeps)
    out = build_report(args.patient, stages, sweeps, args.output)
    print(f"report of patient {args.patient}: {out}")
    return 0
