"""Bad inputs, every subcommand: one clear message naming the input, the documented exit code, no
traceback, nothing left on disk. The table is `bad_inputs.CASES`; known defects are strict xfails
(the reason says what is wrong, the final report of the reliability task says how to fix it)."""
from __future__ import annotations

import os
import resource
import subprocess
import sys
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from bad_inputs import CASES, Env, judge, run_case, run_cli
from bad_inputs.images import bad_huge_header
from kidmesh.cli import build_parser
from reliability_assets import Assets, ellipsoid_volume, write_nifti

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="session")
def assets(tmp_path_factory) -> Assets:
    return Assets(tmp_path_factory.mktemp("reliability-assets"))


def _param(c):
    marks = [pytest.mark.xfail(strict=True, reason=c.xfail)] if c.xfail else []
    if c.slow:
        marks.append(pytest.mark.slow)
    return pytest.param(c, id=c.id, marks=marks)


@pytest.mark.parametrize("case", [_param(c) for c in CASES])
def test_bad_input(case, tmp_path, assets):
    setup, outcome = run_case(case, tmp_path / "case", assets)
    problems = judge(case, setup, outcome)
    assert not problems, f"{case.id}: {'; '.join(problems)}\nstderr:\n{outcome.stderr}\n{outcome.crash or ''}"


def test_table_is_large_and_covers_every_registered_subcommand():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    registered = set(sub.choices)
    covered = {c.command for c in CASES}
    assert registered <= covered, f"subcommands without bad-input cases: {sorted(registered - covered)}"
    assert len(CASES) >= 40
    assert len({c.id for c in CASES}) == len(CASES), "case ids must be unique"
    assert {c.code for c in CASES} == {1, 2, 3, 4}, "every documented non-zero exit code is exercised"


# ------------------------------------------------------------------------------ positive controls
# The same valid inputs the bad cases are derived from must pass, or the table would prove nothing.

def test_valid_inputs_succeed_and_write_their_outputs(tmp_path, assets):
    image = assets.copy("image", tmp_path / "image.nii.gz")
    o = run_cli(["preprocess", "-i", str(image), "-o", str(tmp_path / "pre"), "--size", "32", "--spacing", "2"])
    assert o.code == 0 and o.crash is None, o.stderr
    assert {p.name for p in (tmp_path / "pre").iterdir()} == {"input.nii.gz", "transform.json"}

    surface = assets.copy("surface", tmp_path / "truth.vtp")
    o = run_cli(["validate", "-i", str(surface)])
    assert o.code == 0, o.stderr
    o = run_cli(["evaluate", "--pred", str(surface), "--truth", str(surface), "--samples", "2000",
                 "--json", str(tmp_path / "m.json")])
    assert o.code == 0 and (tmp_path / "m.json").is_file(), o.stderr

    mesh = assets.copy("mesh_dir", tmp_path / "mesh")
    o = run_cli(["solve", "-m", str(mesh), "-o", str(tmp_path / "res"), "--no-p2-file"])
    assert o.code == 0, o.stderr
    assert {"result.vtu", "wall.vtp", "summary.json"} <= {p.name for p in (tmp_path / "res").iterdir()}
    assert not list(tmp_path.rglob("*.partial*"))


def test_extreme_but_representable_intensities_give_the_same_crop(tmp_path):
    """An image scaled by 1e30 (still finite in float32) is the same image for a z-scored crop:
    the crop must equal the unscaled one (z-score is scale-invariant; tolerance 1e-4 in z units)."""
    image, _, affine = ellipsoid_volume()
    write_nifti(tmp_path / "plain.nii.gz", image, affine)
    write_nifti(tmp_path / "scaled.nii.gz", (image.astype(np.float64) * 1e30).astype(np.float32), affine)
    for name in ("plain", "scaled"):
        o = run_cli(["preprocess", "-i", str(tmp_path / f"{name}.nii.gz"), "-o", str(tmp_path / name),
                     "--size", "32", "--spacing", "2", "--center=2,1,-1"])
        assert o.code in (0, 2), o.stderr + (o.crash or "")
        if o.code == 2:       # refusing is acceptable, with a message naming the file
            assert "scaled.nii.gz" in o.message()
            return
    plain = np.asarray(nib.load(tmp_path / "plain" / "input.nii.gz").dataobj)
    scaled = np.asarray(nib.load(tmp_path / "scaled" / "input.nii.gz").dataobj)
    assert np.isfinite(scaled).all()
    assert np.abs(plain - scaled).max() < 1e-4


# ------------------------------------------------------------------------------ real processes
# In-process runs cannot see what C libraries (VTK, ITK) write to the stderr file descriptor, nor a
# crash of the interpreter; these run `python -m kidmesh` for a few representative cases.

SUBPROCESS_CASES = {
    "preprocess-missing": None,
    "preprocess-random-gz": None,
    "reconstruct-noise": None,
    "solve-faces-json-missing": None,
    "evaluate-mask-nonbinary": None,
    "phantom-patients-zero": None,
    "mesh-landmark-far": None,
    "train-config-missing": None,
    "solve-flow-and-velocity": None,
    "validate-not-a-mesh": None,
    "report-result-garbage": None,
}


def _run_subprocess(argv: list[str], limit_bytes: int | None = None) -> subprocess.CompletedProcess:
    def limit():
        if limit_bytes is not None:
            resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))

    env = dict(os.environ, PYTHONWARNINGS="default")
    return subprocess.run([sys.executable, "-m", "kidmesh", *argv], capture_output=True, text=True, cwd=ROOT,
                          env=env, preexec_fn=limit, timeout=120)


@pytest.mark.parametrize("case_id", [
    pytest.param(k, id=k, marks=[pytest.mark.xfail(strict=True, reason=v)] if v else [])
    for k, v in SUBPROCESS_CASES.items()])
def test_real_process_prints_one_message_and_no_traceback(case_id, tmp_path, assets):
    case = next(c for c in CASES if c.id == case_id)
    setup = case.build(Env(tmp_path, assets))
    proc = _run_subprocess(setup.argv)
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert proc.returncode == case.code, proc.stderr
    assert "Traceback" not in proc.stderr
    if lines and lines[0].startswith("usage: "):     # argparse: its usage block, then the error
        lines = lines[1:]
        while lines and lines[0].startswith(" "):
            lines = lines[1:]
    # one message: the error line, optionally followed by its indented reasons; nothing else
    assert lines and lines[0].startswith(f"kidmesh {case.command}: error: "), proc.stderr
    assert all(ln.startswith("  ") for ln in lines[1:]), proc.stderr
    assert setup.name in lines[0]


def test_huge_header_is_refused_before_allocation(tmp_path):
    """2048^3 float32 declared (32 GiB): under a 2 GiB address-space limit the command must still
    end with the size message and exit 2, so nothing of that size was allocated."""
    image = bad_huge_header(Env(tmp_path, None))  # type: ignore[arg-type]
    proc = _run_subprocess(["preprocess", "-i", str(image), "-o", str(tmp_path / "out")],
                           limit_bytes=2 * 1024 ** 3)
    assert proc.returncode == 2, proc.stderr
    assert "more than the limit" in proc.stderr and "huge_header.nii.gz" in proc.stderr
    assert "Traceback" not in proc.stderr and "MemoryError" not in proc.stderr
    assert not (tmp_path / "out").exists()
