"""A full disk gives exit 4 with one message naming the output, and leaves nothing behind.

A 160 kB tmpfs is mounted for the test (needs root and a kernel that allows it; skipped
otherwise): the commands' outputs (a 96^3 cropped image, a mesh folder) do not fit in it."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def full_disk(tmp_path):
    mount = tmp_path / "full"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=160k", "tmpfs", str(mount)], capture_output=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({done.stderr.decode().strip()[:120]}); needs root")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], capture_output=True)


def _kidmesh(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "kidmesh", *argv], capture_output=True, text=True, cwd=ROOT,
                          timeout=600)


def test_preprocess_onto_a_full_disk_is_exit_4_and_leaves_nothing(full_disk, tmp_path):
    import nibabel as nib

    rng = np.random.default_rng(0)
    image = tmp_path / "mru.nii.gz"
    nib.save(nib.Nifti1Image(rng.normal(100.0, 30.0, (96, 96, 96)).astype(np.float32), np.eye(4)), image)
    out = full_disk / "crop"
    done = _kidmesh("preprocess", "-i", str(image), "-o", str(out), "--size", "96", "--center", "48,48,48")
    assert done.returncode == 4, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert "Traceback" not in done.stderr
    assert any("no space left" in line and "crop" in line for line in lines), done.stderr
    assert list(full_disk.iterdir()) == []          # no output, no temporary leftovers
