from foundation.run_status import failure_reason, rule_failure, stage_failures


def _log(folder, name, text):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(text)


def test_first_failed_step_is_reported(tmp_path):
    stage = tmp_path / "p1" / "pre"
    _log(stage, "preprocess.log", "done\n")
    _log(stage, "validate.log", "checking\nkidmesh validate: error: surface.vtp: not watertight (12 open edges)\n")
    _log(stage, "mesh_edge~0.6.log", "kidmesh mesh: error: later failure\n")
    records = stage_failures(tmp_path, "p1", "pre", {"validate": True, "mesh": True, "preprocess": False})
    assert records == [{"patient": "p1", "stage": "pre", "rule": "validate",
                        "reason": "surface.vtp: not watertight (12 open edges)"}]


def test_logs_of_finished_steps_are_ignored(tmp_path):
    stage = tmp_path / "p1" / "post"
    _log(stage, "solve_edge~0.6_viscosity~0.002_flow~1.log", "kidmesh solve: error: stale\n")
    assert stage_failures(tmp_path, "p1", "post", {"solve": False}) == []


def test_traceback_without_message_is_a_bug(tmp_path):
    _log(tmp_path, "x.log", "Traceback (most recent call last):\n  ...\nValueError\n")
    assert "internal error" in failure_reason(tmp_path / "x.log")
    # the exception itself is the message: the last traceback's unindented line
    _log(tmp_path, "y.log", "Traceback (most recent call last):\n  File \"a.py\", line 3, in f\n    max([])\n"
                            "    ^^^^^^^\nValueError: max() arg is an empty sequence\n")
    assert failure_reason(tmp_path / "y.log") == (f"internal error (a bug): ValueError: max() arg is an empty "
                                                  f"sequence; see {tmp_path / 'y.log'}")
    _log(tmp_path, "ok.log", "all fine\n")
    assert failure_reason(tmp_path / "ok.log") is None


def test_unfinished_step_without_message(tmp_path):
    stage = tmp_path / "p2" / "pre"
    _log(stage, "mesh_edge~1.log", "Killed\n")
    records = stage_failures(tmp_path, "p2", "pre", {"validate": False, "mesh": True, "solve": True})
    assert records[0]["rule"] == "mesh" and "not finished: see" in records[0]["reason"]
    records = stage_failures(tmp_path, "p3", "pre", {"preprocess": True, "solve": True})
    assert records[0]["rule"] == "preprocess" and "did not run" in records[0]["reason"]


def test_rule_failure_of_a_patient_rule(tmp_path):
    _log(tmp_path / "p1", "report.log", "kidmesh report: error: summary.json: no 'faces' record\n")
    assert rule_failure(tmp_path / "p1" / "report.log", "p1", None, "report") == {
        "patient": "p1", "stage": None, "rule": "report", "reason": "summary.json: no 'faces' record"}
    _log(tmp_path / "p2", "report.log", "Killed\n")
    assert rule_failure(tmp_path / "p2" / "report.log", "p2", None, "report")["reason"].startswith("not finished: see")
    assert "did not run" in rule_failure(tmp_path / "p3" / "report.log", "p3", None, "report")["reason"]
