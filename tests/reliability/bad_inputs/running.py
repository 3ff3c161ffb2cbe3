"""Run one bad-input case in-process and judge what it did against the table's contract."""
from __future__ import annotations

import contextlib
import io
import os
import re
import traceback
from dataclasses import dataclass, field
from pathlib import Path

from kidmesh.cli import main
from reliability_assets import Assets

from .common import Case, Env, Setup

ERROR_LINE = re.compile(r"^kidmesh( \S+)?: error: ")


@dataclass
class Outcome:
    code: int | None
    stdout: str
    stderr: str
    crash: str | None = None           # the traceback of an exception that escaped main()
    changed: list[str] = field(default_factory=list)

    def error_lines(self) -> list[str]:
        return [ln for ln in self.stderr.splitlines() if ERROR_LINE.match(ln)]

    def message(self) -> str:
        """The error line and the indented reason lines after it."""
        lines = self.stderr.splitlines()
        for i, ln in enumerate(lines):
            if ERROR_LINE.match(ln):
                more = []
                for m in lines[i + 1:]:
                    if not m.startswith("  "):
                        break
                    more.append(m)
                return "\n".join([ln] + more)
        return ""


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder below `root` -> (size, mtime_ns)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = p.lstat()
            out[str(p.relative_to(root))] = (st.st_size if name in filenames else -1, st.st_mtime_ns)
    return out


def run_cli(argv: list[str]) -> Outcome:
    """`kidmesh.cli.main(argv)` with stdout/stderr captured; an escaping exception is a crash."""
    out, err = io.StringIO(), io.StringIO()
    code, crash = None, None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:   # argparse
            code = exc.code if isinstance(exc.code, int) else 1
        except Exception:           # noqa: BLE001 - this is what the table looks for
            crash = traceback.format_exc()
    return Outcome(code, out.getvalue(), err.getvalue(), crash)


def run_case(c: Case, tmp: Path, assets: Assets) -> tuple[Setup, Outcome]:
    tmp.mkdir(parents=True, exist_ok=True)
    setup = c.build(Env(tmp, assets))
    before = snapshot(tmp)
    outcome = run_cli(setup.argv)
    after = snapshot(tmp)
    outcome.changed = sorted({k for k in set(before) | set(after) if before.get(k) != after.get(k)})
    return setup, outcome


def judge(c: Case, setup: Setup, o: Outcome) -> list[str]:
    """The broken promises of one run (empty: the case passes)."""
    problems = []
    if o.crash is not None:
        last = o.crash.strip().splitlines()[-1]
        return [f"traceback: {last}"]
    if "Traceback (most recent call last)" in o.stderr:
        problems.append("traceback on stderr")
    if o.code != c.code:
        problems.append(f"exit code {o.code}, expected {c.code}")
    errors = o.error_lines()
    if len(errors) != 1:
        problems.append(f"{len(errors)} error lines on stderr, expected 1")
    message = o.message()
    if not re.search(c.pattern, message, flags=re.IGNORECASE | re.DOTALL):
        problems.append(f"message does not match /{c.pattern}/")
    if setup.name not in message:
        problems.append(f"message does not name {setup.name!r}")
    if o.changed:
        shown = ", ".join(o.changed[:4]) + (" ..." if len(o.changed) > 4 else "")
        problems.append(f"left output behind: {shown}")
    return problems
