"""Bad inputs of `kidmesh phantom`: bad cohort and image parameters, bad output folders."""
from __future__ import annotations

from pathlib import Path

from .common import CANNOT_CREATE, Setup, Stage, args_case, output_below_a_file, write_file

STAGE = Stage("phantom")


def phantom_argv(out: Path, *extra: str) -> list[str]:
    return ["phantom", "--out", str(out), "--patients", "1", "--seed", "1", "--size", "32", "--voxel-mm", "4",
            *extra]


STAGE.add("phantom-patients-zero", "--patients 0",
          args_case(lambda e: ["phantom", "--out", str(e.p("cohort")), "--patients", "0", "--seed", "1"], "--patients"),
          2, r"--patients must be at least 1")
STAGE.add("phantom-seed-negative", "--seed -1",
          args_case(lambda e: ["phantom", "--out", str(e.p("cohort")), "--patients", "1", "--seed=-1"], "--seed"), 2,
          r"--seed")
STAGE.add("phantom-voxel-negative", "--voxel-mm -1",
          args_case(lambda e: ["phantom", "--out", str(e.p("cohort")), "--patients", "1", "--seed", "1",
                               "--voxel-mm=-1"], "voxel"), 2, r"voxel")
STAGE.add("phantom-split-malformed", "--split with two numbers",
          args_case(lambda e: phantom_argv(e.p("cohort"), "--split", "0.8,0.2"), "--split"), 2,
          r"three comma-separated")


@STAGE.case("phantom-out-is-file", "--out names an existing file", 2, r"file|not a folder|exists")
def _(e):
    return Setup(phantom_argv(write_file(e.p("cohort"), "x\n")), "cohort")


STAGE.add("phantom-out-uncreatable", "--out below a regular file",
          output_below_a_file("cohort", lambda e, out: phantom_argv(out)), 4, CANNOT_CREATE)
STAGE.add("phantom-snr-zero", "--snr 0", args_case(lambda e: phantom_argv(e.p("cohort"), "--snr", "0"), "SNR"), 2,
          r"positive")
STAGE.add("phantom-size-tiny", "--size 4",
          args_case(lambda e: ["phantom", "--out", str(e.p("c")), "--patients", "1", "--seed", "1", "--size", "4"],
                    "size"), 2, r"at least 16")
STAGE.add("phantom-slice-zero", "--slice-mm 0",
          args_case(lambda e: phantom_argv(e.p("cohort"), "--slice-mm", "0"), "slice"), 2, r"positive")
