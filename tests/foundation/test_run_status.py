from foundation.run_status import failure_reason, stage_failures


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
    _log(tmp_path, "ok.log", "all fine\n")
    assert failure_reason(tmp_path / "ok.log") is None


def test_unfinished_step_without_message(tmp_path):
    stage = tmp_path / "p2" / "pre"
    _log(stage, "mesh_edge~1.log", "Killed\n")
    records = stage_failures(tmp_path, "p2", "pre", {"validate": False, "mesh": True, "solve": True})
    assert records[0]["rule"] == "mesh" and "not finished: see" in records[0]["reason"]
    records = stage_failures(tmp_path, "p3", "pre", {"preprocess": True, "solve": True})
    assert records[0]["rule"] == "preprocess" and "did not run" in records[0]["reason"]
