"""The CLI steps the benchmarks run as a user would: one `kidmesh` command, and a surface meshed
and solved into a folder (kept, so that a rerun resumes). Not part of the package."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

KIDMESH = str(Path(sys.executable).parent / "kidmesh")


def kidmesh(*args: str) -> None:
    """Run `kidmesh ARGS`; RuntimeError with the command's last output line when it fails."""
    done = subprocess.run([KIDMESH, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, check=False)
    if done.returncode != 0:
        tail = done.stdout.strip().splitlines()[-1:] or ["(no output)"]
        raise RuntimeError(f"kidmesh {args[0]} exit {done.returncode}: {tail[0][:300]}")


def meshed_and_solved(folder: Path, surface: Path, edge_mm: str, *mesh_args: str, threads: str = "1") -> dict:
    """`kidmesh mesh` of `surface` into folder/mesh at `edge_mm` and `kidmesh solve` (Stokes, the
    defaults: 1 mL/min, 0.002 Pa.s) into folder/flow, each skipped when its output exists; the
    solve's summary.json."""
    summary = folder / "flow" / "summary.json"
    if not summary.exists():
        if not (folder / "mesh" / "faces.json").exists():
            kidmesh("mesh", "-i", str(surface), "-o", str(folder / "mesh"), "--edge-mm", edge_mm, "--threads", threads,
                    *mesh_args)
        kidmesh("solve", "-m", str(folder / "mesh"), "-o", str(folder / "flow"), "--no-p2-file")
    return json.loads(summary.read_text())
