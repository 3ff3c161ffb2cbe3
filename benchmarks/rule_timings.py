"""Per-rule timings of a workflow run, from the Snakemake `benchmark:` files, as markdown.

    .venv/bin/python benchmarks/rule_timings.py [results/benchmarks] [-o benchmarks/results_rules.md]

Every rule writes `results/benchmarks/<patient>/<stage>/<rule>[_<wildcards>].tsv` (one row: wall
seconds `s`, peak resident memory `max_rss` in MB, `cpu_time` in s). The table lists each job
and, per rule, the count, total and largest wall time; the sum over jobs is the serial cost of
the run (with two cores Snakemake runs two jobs at a time when their threads allow).
"""
from __future__ import annotations

import argparse
import csv
import datetime
import platform
from collections import defaultdict
from pathlib import Path


def read_rows(folder: Path) -> list[dict]:
    rows = []
    for path in sorted(folder.rglob("*.tsv")):
        with path.open(newline="") as handle:
            record = next(csv.DictReader(handle, delimiter="\t"), None)
        if record is None:
            continue
        rel = path.relative_to(folder).with_suffix("")
        job = rel.name
        rule = job.split("_", 1)[0]
        rows.append({"job": str(rel), "rule": rule, "s": float(record["s"]),
                     "max_rss_mb": float(record["max_rss"]) if record.get("max_rss") not in (None, "", "-") else float("nan"),
                     "cpu_s": float(record["cpu_time"]) if record.get("cpu_time") not in (None, "", "-") else float("nan")})
    return rows


def markdown(rows: list[dict], folder: Path) -> str:
    by_rule: dict[str, list[dict]] = defaultdict(list)
    for row in rows:
        by_rule[row["rule"]].append(row)
    lines = [f"# Workflow rule timings ({folder})", "",
             f"From the Snakemake benchmark files; {datetime.date.today().isoformat()}, "
             f"{platform.node()} ({platform.machine()}).", "",
             "| rule | jobs | total wall s | largest wall s | total CPU s | largest peak RSS MB |",
             "|---|---|---|---|---|---|"]
    for rule, items in sorted(by_rule.items(), key=lambda kv: -sum(r["s"] for r in kv[1])):
        lines.append(f"| {rule} | {len(items)} | {sum(r['s'] for r in items):.1f} | "
                     f"{max(r['s'] for r in items):.1f} | {sum(r['cpu_s'] for r in items):.1f} | "
                     f"{max(r['max_rss_mb'] for r in items):.0f} |")
    lines.append(f"| **all** | {len(rows)} | {sum(r['s'] for r in rows):.1f} | | "
                 f"{sum(r['cpu_s'] for r in rows):.1f} | |")
    lines += ["", "| job | wall s | CPU s | peak RSS MB |", "|---|---|---|---|"]
    lines += [f"| {r['job']} | {r['s']:.1f} | {r['cpu_s']:.1f} | {r['max_rss_mb']:.0f} |" for r in rows]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("folder", nargs="?", type=Path, default=Path("results/benchmarks"))
    ap.add_argument("-o", "--output", type=Path, default=None)
    args = ap.parse_args(argv)
    rows = read_rows(args.folder)
    if not rows:
        print(f"{args.folder}: no benchmark files")
        return 2
    text = markdown(rows, args.folder)
    if args.output:
        args.output.write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
