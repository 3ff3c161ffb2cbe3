"""The bad-input table: every `kidmesh` subcommand against the messy inputs of clinical research.

Each `Case` builds its bad input in an empty folder and names the command line to run. The
contract every case is judged by (`judge`):

  * the exit code is the documented one (foundation/errors.py: 1 not acceptable, 2 bad input,
    3 computation failed, 4 environment);
  * stderr holds exactly ONE error message (one `<prog>: error:` line, possibly followed by
    indented reason lines) that matches the case's pattern and names the bad input;
  * no traceback;
  * nothing on disk changed: no output file or folder, no `*.partial` leftover, no input touched.

One module a subcommand holds its cases (`preprocess`, `reconstruct`, ...), `images` and
`surfaces` the bad files several subcommands share, `common` the case type and the builders'
helpers, `running` the run and the judge. `run_case` runs the command in-process through
`kidmesh.cli.main` (fast: the heavy imports are paid once per process);
`tests/reliability/test_bad_inputs.py` runs the table under pytest and
`benchmarks/bad_inputs_table.py` writes it as markdown. A case with `xfail` documents a defect
of the module under test (the reason says what is wrong; the test is a strict xfail).
"""
from __future__ import annotations

from . import (evaluate, mesh, phantom, preprocess, pyeloplasty, reconstruct, report, solve, synth, train, train_locator,
               uncertainty, validate)
from .common import Case, Env, Setup
from .running import Outcome, judge, run_case, run_cli

__all__ = ["CASES", "Case", "Env", "Outcome", "Setup", "commands_covered", "judge", "run_case", "run_cli"]

STAGES = (preprocess, reconstruct, validate, pyeloplasty, mesh, evaluate, solve, uncertainty, report, phantom, synth, train,
          train_locator)
CASES: list[Case] = [c for stage in STAGES for c in stage.STAGE.cases]


def commands_covered() -> set[str]:
    return {c.command for c in CASES}
