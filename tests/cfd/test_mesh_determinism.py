"""The same surface gives the same volume mesh: `kidmesh mesh` twice, byte-identical files.

fTetWild shuffles its triangle insertion order from std::random_device and keeps random state
between calls in one process; `cfd.tetwild_process` runs it in a fresh process with that seed
pinned (benchmarks/results_determinism.md). Both runs here are in this one test process, so
state left behind by the first run would show in the second.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import trimesh

from cfd.surface import write_surface
from cfd.tetwild_process import RANDOM_DEVICE_SYMBOL, relocation_offsets
from kidmesh.cli import main
from pytetwild import PyfTetWildWrapper

MESH_FILES = ("mesh-complete.mesh.vtu", "mesh-complete.exterior.vtp", "walls_combined.vtp",
              "mesh-surfaces/wall.vtp", "mesh-surfaces/outlet.vtp", "mesh-surfaces/inlet_1.vtp",
              "capped_surface.vtp")


def _without_timings(record: dict) -> dict:
    """faces.json or mesh_report.json without what may differ between two runs: when they ran
    and how long they took."""
    record.pop("timing_s", None)
    record.get("tetrahedralization", {}).pop("tetwild_seconds", None)
    for key in ("created_utc", "wall_time_s"):
        record["provenance"].pop(key)
    return record


@pytest.fixture(scope="module")
def open_tube(tmp_path_factory) -> Path:
    """An open cylinder, r 1.5 mm, 6 mm along z, its two planar ends to be capped."""
    m = trimesh.creation.cylinder(radius=1.5, height=6.0, sections=24)
    keep = np.abs(m.face_normals[:, 2]) < 0.5
    path = tmp_path_factory.mktemp("surface") / "tube.vtp"
    write_surface(path, np.asarray(m.vertices), np.asarray(m.faces)[keep])
    return path


def test_the_extension_calls_random_device_through_a_slot_we_can_pin(tmp_path):
    assert len(relocation_offsets(PyfTetWildWrapper.__file__, RANDOM_DEVICE_SYMBOL)) >= 1
    assert relocation_offsets(PyfTetWildWrapper.__file__, "no_such_symbol") == []
    not_elf = tmp_path / "text.so"
    not_elf.write_text("not a shared object")
    assert relocation_offsets(not_elf, RANDOM_DEVICE_SYMBOL) == []


def test_meshing_the_same_surface_twice_gives_byte_identical_files(open_tube, tmp_path, capsys):
    outputs = [tmp_path / f"run{i}" for i in (1, 2)]
    for out in outputs:
        code = main(["mesh", "-i", str(open_tube), "-o", str(out), "--cap-open-ends", "--edge-mm", "0.6",
                     "--outlet", "0,0,3"])
        assert code == 0, capsys.readouterr().err
    first, second = outputs
    for name in MESH_FILES:
        assert (first / name).read_bytes() == (second / name).read_bytes(), name
    for name in ("faces.json", "mesh_report.json"):
        a, b = (_without_timings(json.loads((out / name).read_text())) for out in outputs)
        assert a == b, name
    report = json.loads((first / "mesh_report.json").read_text())["tetrahedralization"]
    assert report["reproducible"] is True and report["seed"] == 0
