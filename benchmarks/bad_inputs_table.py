"""Run the whole bad-input table (tests/reliability/bad_inputs/) and write it as markdown.

    .venv/bin/python benchmarks/bad_inputs_table.py [-o benchmarks/results_bad_inputs.md] [-k SUBSTRING]

Every case runs in-process through `kidmesh.cli.main` in its own temporary folder; a row gives
the input, the subcommand, the exit code (expected), the first line of the message and the verdict
(`pass`, `FAIL: <what>`, or `known defect` for the cases marked xfail, with the defect).
"""
from __future__ import annotations

import argparse
import datetime
import platform
import re
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests" / "reliability"))
sys.path.insert(0, str(ROOT))        # the cases import helpers of other test folders (tests.kidmesh...)

from bad_inputs import CASES, judge, run_case  # noqa: E402
from reliability_assets import Assets  # noqa: E402


# Faults that need the operating system's help (a full file system, SIGKILL of a running DAG)
# are measured by their own test and study; this table points to them so that it lists every
# kind of trouble a user can meet.
FAULTS = [
    "",
    "## Faults measured outside this table",
    "",
    "| fault | where it is checked | expected behaviour | measured |",
    "|---|---|---|---|",
    "| disk full while writing (160 kB tmpfs) | `tests/reliability/test_disk_full.py` (root only; "
    "part of `make test`) | exit 4, one message \"no space left\" naming the output, nothing left behind "
    "(no file, no `.partial`, no empty folder) | the test's assertions, every CI run |",
    "| `kill -9` of the whole Snakemake process group, repeatedly, then a rerun | `benchmarks/fault_kill.py` "
    "(`make faults`), [results_faults.md](results_faults.md) | the rerun completes, no finished output "
    "is redone, no `.partial` is left, deterministic outputs equal an uninterrupted run | see that file "
    "(last study: 9 kills, 0 redone, 0 left, 20/20 identical) |",
    "| an image too large to read (1024^3 and 4096^3 headers) | this table (`preprocess-*-huge`) and "
    "`tests/kidmesh/test_volume_io.py` | refused from the header, before any voxel is read | this table |",
]

_TMP = re.compile(r"/tmp/kidmesh-bad-inputs-[^/\s]*/case\d+/")


def _cell(text: str, limit: int = 220) -> str:
    text = _TMP.sub("", " ".join(text.split()))
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return text.replace("|", "\\|")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("-o", "--output", type=Path, default=ROOT / "benchmarks" / "results_bad_inputs.md")
    parser.add_argument("-k", default="", help="run only the cases whose id contains this")
    args = parser.parse_args(argv)

    cases = [c for c in CASES if args.k in c.id]
    rows, counts = [], {"pass": 0, "FAIL": 0, "known defect": 0, "fixed (xfail passes)": 0}
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="kidmesh-bad-inputs-") as tmp:
        assets = Assets(Path(tmp) / "assets")
        for i, c in enumerate(cases):
            t0 = time.perf_counter()
            setup, outcome = run_case(c, Path(tmp) / f"case{i:03d}", assets)
            problems = judge(c, setup, outcome)
            if c.xfail:
                verdict = "known defect" if problems else "fixed (xfail passes)"
            else:
                verdict = "pass" if not problems else "FAIL"
            counts[verdict] += 1
            shown = outcome.message() or (outcome.crash or outcome.stderr).strip().splitlines()[-1:] or [""]
            message = shown if isinstance(shown, str) else shown[0]
            detail = "; ".join(problems)
            if c.xfail:
                detail = f"{detail} ({c.xfail})" if problems else c.xfail
            rows.append(f"| {c.id} | {_cell(c.what, 90)} | {c.command} | {outcome.code} ({c.code}) | "
                        f"{_cell(message)} | {verdict}{': ' + _cell(detail, 300) if detail else ''} |")
            print(f"{c.id:45s} {verdict:12s} {time.perf_counter() - t0:5.1f} s  {detail[:120]}", file=sys.stderr)
    total = time.perf_counter() - start
    header = [
        "# Bad-input table: every `kidmesh` subcommand against messy inputs",
        "",
        f"- Date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC",
        f"- Machine: {platform.node() or 'shared VM'} ({platform.machine()}, 2-core shared VM), "
        f"Python {platform.python_version()}",
        f"- Command: `.venv/bin/python benchmarks/bad_inputs_table.py{' -k ' + args.k if args.k else ''}`",
        f"- {len(cases)} cases in {total:.0f} s: {counts['pass']} pass, {counts['FAIL']} fail, "
        f"{counts['known defect']} known defects (strict xfail in tests/reliability/test_bad_inputs.py), "
        f"{counts['fixed (xfail passes)']} marked defects that now pass",
        "",
        "A case passes when the exit code is the documented one (1 not acceptable, 2 bad input, "
        "3 computation failed, 4 environment), stderr holds exactly one error message that matches "
        "the case's pattern and names the input, there is no traceback, and nothing on disk changed "
        "(no output, no `*.partial` leftover). Paths in the messages are shown relative to each case's "
        "temporary folder.",
        "",
        "| case | input | subcommand | exit (expected) | message | verdict |",
        "|---|---|---|---|---|---|",
    ]
    defects = ["", "## Known defects (strict xfail; the fix is in the reliability report)", ""]
    defects += [f"- `{c.id}` ({c.command}): {c.xfail}" for c in cases if c.xfail]
    args.output.write_text("\n".join(header + rows + defects + FAULTS) + "\n", encoding="utf-8")
    print(f"wrote {args.output}: {counts}", file=sys.stderr)
    return 0 if counts["FAIL"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
