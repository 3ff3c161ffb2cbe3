"""Cohort summary across patients: one row per patient with pre/post pressure drop, resistance,
wall shear stress, their relative changes, and a status.

    rows = cohort_rows([(patient, stage, summary.json path), ...], read_failures([failed.json, ...]))
    write_cohort(rows, "cohort.tsv", "cohort.html")

With a virtual post-operative stage (`kidmesh pyeloplasty`; stage 'virtual') for any patient, the
tables add its values and their change against pre beside each quantity; it never decides the
status of a patient by its absence (it is optional), only by a failure record.

Status: 'failed' when any failure record names the patient (the reasons are listed, e.g.
"post/mesh: the outlet could not be detected", "report: <its error>"); 'incomplete' when a
stage's summary is missing without a failure record, or a record says so (a patient with one
stage only); else 'ok'. A failure record is {patient, stage, rule, reason[, status]} (stage and
rule may be null; status 'failed', the default, or 'incomplete'); a failure file holds one
record or a list.
"""
from __future__ import annotations

import html
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cfd import sweeps as sw
from foundation.atomic import write_text_atomic
from foundation.errors import InputError
from foundation.json_file import read_json

STAGES = ("pre", "post")            # the measured stages: a patient without one is incomplete
VIRTUAL = "virtual"                  # the virtual post of a planned pyeloplasty, made from pre
RECORD_STATUSES = ("failed", "incomplete")
# (column stem, summary key, unit)
QUANTITIES = (("pressure_drop", "pressure_drop_Pa", "Pa"), ("pressure_drop_cmH2O", "pressure_drop_cmH2O", "cmH2O"),
              ("resistance", "resistance_Pa_s_per_mL", "Pa.s/mL"), ("wss_mean", "wss_mean_Pa", "Pa"),
              ("wss_p99", "wss_p99_Pa", "Pa"))


@dataclass
class CohortRow:
    """One patient: values[stage][summary key] (None when missing) and the status."""

    patient: str
    status: str
    reasons: list[str] = field(default_factory=list)
    values: dict[str, dict[str, float | None]] = field(default_factory=dict)

    def change_pct(self, key: str, of: str = "post") -> float | None:
        """100 (of - pre) / |pre| of one summary key (`of`: 'post' or 'virtual')."""
        pre = self.values.get("pre", {}).get(key)
        post = self.values.get(of, {}).get(key)
        d = sw.relative_deviation(post, pre)
        return None if d is None else 100.0 * d


def read_failures(paths: Iterable[str | Path]) -> list[dict[str, Any]]:
    """All failure records of the given files; InputError names a malformed file."""
    records: list[dict[str, Any]] = []
    for path in paths:
        path = Path(path)
        data = read_json(path, "failure record file")
        items = data if isinstance(data, list) else [data]
        for i, item in enumerate(items):
            if not isinstance(item, dict) or not isinstance(item.get("patient"), str) or not item.get("reason"):
                raise InputError(f"failure record {i} needs at least 'patient' (text) and 'reason'", path)
            status = item.get("status", "failed")
            if status not in RECORD_STATUSES:
                raise InputError(f"failure record {i}: status must be one of {', '.join(RECORD_STATUSES)}", path)
            records.append({"patient": item["patient"], "stage": item.get("stage"), "rule": item.get("rule"),
                            "reason": str(item["reason"]), "status": status, "file": str(path)})
    return records


def _read_summary(path: Path) -> dict:
    data = read_json(path, "summary.json")
    if not isinstance(data, dict):
        raise InputError("summary.json must hold a JSON object", path)
    return data


def cohort_rows(summaries: Sequence[tuple[str, str, Path]], failures: Sequence[Mapping[str, Any]] = ()
                ) -> list[CohortRow]:
    """Rows sorted by patient id. summaries: (patient, stage, summary.json path) with stage
    'pre', 'post' or 'virtual'; a summary listed twice for one patient and stage is an InputError."""
    values: dict[str, dict[str, dict[str, float | None]]] = {}
    for patient, stage, path in summaries:
        if stage not in (*STAGES, VIRTUAL):
            raise InputError(f"stage must be 'pre', 'post' or '{VIRTUAL}', got {stage!r} for patient {patient}",
                             path)
        if stage in values.get(patient, {}):
            raise InputError(f"two summaries for patient {patient}, stage {stage}", path)
        s = _read_summary(path)
        record = {key: sw.summary_value(s, key) for _, key, _ in QUANTITIES}
        if record["pressure_drop_cmH2O"] is None and record["pressure_drop_Pa"] is not None:
            record["pressure_drop_cmH2O"] = record["pressure_drop_Pa"] / sw.CMH2O_PA
        values.setdefault(patient, {})[stage] = record
    reasons: dict[str, list[str]] = {}
    failed: set[str] = set()
    for f in failures:
        where = "/".join(str(x) for x in (f.get("stage"), f.get("rule")) if x)
        reasons.setdefault(f["patient"], []).append(f"{where}: {f['reason']}" if where else f["reason"])
        if f.get("status", "failed") == "failed":
            failed.add(f["patient"])
    rows = []
    for patient in sorted(set(values) | set(reasons)):
        have = values.get(patient, {})
        if patient in failed:
            status, why = "failed", reasons[patient]
        elif patient in reasons:
            status, why = "incomplete", reasons[patient]
        elif any(s not in have for s in STAGES):
            status, why = "incomplete", [f"no {s} summary" for s in STAGES if s not in have]
        else:
            status, why = "ok", []
        values_of = {s: have.get(s, {}) for s in STAGES}
        values_of.update({VIRTUAL: have[VIRTUAL]} if VIRTUAL in have else {})
        rows.append(CohortRow(patient, status, why, values_of))
    return rows


def _has_virtual(rows: Sequence[CohortRow]) -> bool:
    return any(r.values.get(VIRTUAL) for r in rows)


def _columns(virtual: bool = False) -> list[str]:
    """The TSV header: per quantity pre, post, change (and virtual, its change vs pre)."""
    cols = ["patient", "status", "reason"]
    for stem, _, unit in QUANTITIES:
        unit_tag = unit.replace("/", "_per_").replace(".", "_")
        cols += [f"{stem}_pre_{unit_tag}", f"{stem}_post_{unit_tag}", f"{stem}_change_pct"]
        cols += [f"{stem}_virtual_{unit_tag}", f"{stem}_virtual_change_pct"] if virtual else []
    return cols


def _cells(r: CohortRow, key: str, virtual: bool) -> list[str]:
    """pre, post, change (and virtual, its change) of one quantity as numbers' text ('' missing)."""
    cells = [_num(r.values.get("pre", {}).get(key)), _num(r.values.get("post", {}).get(key)),
             _num(r.change_pct(key))]
    if virtual:
        cells += [_num(r.values.get(VIRTUAL, {}).get(key)), _num(r.change_pct(key, VIRTUAL))]
    return cells


def _num(x: float | None) -> str:
    return "" if x is None else f"{x:.6g}"


def _pct(x: float | None) -> str:
    return "" if x is None else f"{x:+.1f} %"


def to_tsv(rows: Sequence[CohortRow]) -> str:
    """Tab-separated table, one header line; empty cells where a value is missing."""
    virtual = _has_virtual(rows)
    lines = ["\t".join(_columns(virtual))]
    for r in rows:
        cells = [r.patient, r.status, "; ".join(r.reasons).replace("\t", " ").replace("\n", " ")]
        for _, key, _ in QUANTITIES:
            cells += _cells(r, key, virtual)
        lines.append("\t".join(cells))
    return "\n".join(lines) + "\n"


def to_html(rows: Sequence[CohortRow], links: Mapping[str, str] | None = None) -> str:
    """A small self-contained HTML table (inline CSS, no scripts)."""
    links = links or {}
    esc = html.escape
    virtual = _has_virtual(rows)
    head = "".join(f"<th colspan={5 if virtual else 3}>{esc(stem.replace('_', ' '))} ({esc(unit)})</th>"
                   for stem, _, unit in QUANTITIES)
    sub = "".join("<th>pre</th><th>post</th><th>change</th>"
                  + ("<th>virtual post</th><th>virtual change</th>" if virtual else "") for _ in QUANTITIES)
    body = []
    for r in rows:
        name = esc(r.patient)
        if r.patient in links:
            name = f'<a href="{esc(links[r.patient], quote=True)}">{name}</a>'
        cells = []
        for _, key, _ in QUANTITIES:
            numbers = _cells(r, key, virtual)
            numbers[2] = _pct(r.change_pct(key))              # the changes as signed percentages
            if virtual:
                numbers[4] = _pct(r.change_pct(key, VIRTUAL))
            cells += numbers
        tds = "".join(f"<td>{esc(c)}</td>" for c in cells)
        body.append(f'<tr class="{r.status}"><td>{name}</td><td>{r.status}</td>'
                    f"<td class=reason>{esc('; '.join(r.reasons))}</td>{tds}</tr>")
    counts = {s: sum(r.status == s for r in rows) for s in ("ok", "failed", "incomplete")}
    return ("<!DOCTYPE html><html lang=en><head><meta charset=utf-8><title>KidMesh cohort summary</title><style>"
            "body{font-family:Arial,sans-serif;margin:24px;color:#1d2733}table{border-collapse:collapse;font-size:13px}"
            "th,td{border:1px solid #d5dbe2;padding:4px 8px;text-align:right}td:nth-child(-n+3){text-align:left}"
            "th{background:#f0f3f6}tr.failed td{background:#fdecec}tr.incomplete td{background:#fff7e0}"
            ".reason{max-width:380px;font-size:12px}</style></head><body>"
            f"<h1>KidMesh cohort summary</h1><p>{len(rows)} patients: {counts['ok']} ok, {counts['failed']} failed, "
            f"{counts['incomplete']} incomplete. Change = (post &minus; pre) / pre"
            f"{'; virtual post: the virtual pyeloplasty of the pre-operative geometry' if virtual else ''}.</p>"
            f"<table><thead><tr><th rowspan=2>patient</th><th rowspan=2>status</th><th rowspan=2>reason</th>{head}</tr>"
            f"<tr>{sub}</tr></thead><tbody>{''.join(body)}</tbody></table></body></html>\n")


def write_cohort(rows: Sequence[CohortRow], tsv_path: str | Path, html_path: str | Path | None = None,
                 links: Mapping[str, str] | None = None) -> None:
    """Write the TSV (and the HTML table) atomically."""
    write_text_atomic(tsv_path, to_tsv(rows))
    if html_path is not None:
        write_text_atomic(html_path, to_html(rows, links))
