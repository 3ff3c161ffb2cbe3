"""What failed in a workflow run, read from the rules' logs, for the cohort summary.

Every rule runs one `kidmesh` subcommand whose user-facing errors are one line
`kidmesh <command>: error: <message>`; a stage rule's log is `LOGS/<patient>/<stage>/<rule>[_...].log`,
the report's `LOGS/<patient>/report.log`.
"""
from __future__ import annotations

import re
from pathlib import Path

_ERROR_LINE = re.compile(r"^kidmesh [\w-]+: error: (?P<reason>.+)$")
# Pipeline order: the first failed step of a stage is the one to report.
STEPS = ("preprocess", "reconstruct", "pyeloplasty", "evaluate", "validate", "mesh", "solve", "uncertainty", "report")
_DID_NOT_RUN = "it did not run (an earlier step failed or the run was stopped)"


def _step_of(log: Path) -> tuple[int, str]:
    rule = log.stem.split("_edge~")[0]
    return (STEPS.index(rule) if rule in STEPS else len(STEPS), rule)


def failure_reason(log: Path) -> str | None:
    """The error message of a failed rule's log, or a generic one naming the log when the
    command died without one (killed, out of memory); None if the log shows no failure."""
    try:
        lines = log.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        match = _ERROR_LINE.match(line.strip())
        if match:
            return match.group("reason")
    starts = [i for i, line in enumerate(lines) if "Traceback (most recent call last)" in line]
    if starts:
        # the exception itself: the first unindented line after the last traceback's frames
        raised = next((line.strip() for line in lines[starts[-1] + 1:] if line.strip() and not line[0].isspace()),
                      "")
        return f"internal error (a bug){': ' + raised if raised else ''}; see {log}"
    return None


def rule_failure(log: str | Path, patient: str, stage: str | None, rule: str) -> dict[str, str | None]:
    """The failure record {patient, stage, rule, reason} of a rule whose output is missing: the
    error of its log, or why the log has none (`stage` None: a rule of the whole patient)."""
    log = Path(log)
    reason = failure_reason(log)
    if reason is None:
        reason = f"not finished: {f'see {log}' if log.is_file() else _DID_NOT_RUN}"
    return {"patient": patient, "stage": stage, "rule": rule, "reason": reason}


def stage_failures(logs_dir: str | Path, patient: str, stage: str,
                   missing_outputs: dict[str, bool]) -> list[dict[str, str]]:
    """Failure records {patient, stage, rule, reason} of the stage's rules whose outputs are
    missing (`missing_outputs` maps a rule name to True when its output does not exist)."""
    folder = Path(logs_dir) / patient / stage
    logs = sorted(folder.glob("*.log"), key=_step_of)
    for log in logs:
        rule = _step_of(log)[1]
        reason = failure_reason(log) if missing_outputs.get(rule, False) else None
        if reason:
            return [{"patient": patient, "stage": stage, "rule": rule, "reason": reason}]
    unfinished = [rule for rule in STEPS if missing_outputs.get(rule, False)]
    if not unfinished:
        return []
    ran = [log for log in logs if _step_of(log)[1] == unfinished[0]]
    where = f"see {ran[0]}" if ran else _DID_NOT_RUN
    return [{"patient": patient, "stage": stage, "rule": unfinished[0], "reason": f"not finished: {where}"}]
