"""Bad inputs of `kidmesh synth`: bad cohort arguments, missing HuBMAP models, bad output folders."""
from __future__ import annotations

from pathlib import Path

from .common import CANNOT_CREATE, Setup, Stage, args_case, output_below_a_file, write_file

STAGE = Stage("synth")


def synth_argv(out: Path, *extra: str) -> list[str]:
    """A valid small command line writing to `out`; `extra` comes last, so its options win."""
    return ["synth", "--out", str(out), "--patients", "1", "--seed", "1", "--spacing-mm", "2.5", *extra]


def _bad_option(*extra: str, name: str):
    return args_case(lambda e: synth_argv(e.p("scenes"), *extra), name)


# (id, what, extra arguments, the name the message must give, its pattern); all exit 2
for case_id, what, extra, name, pattern in (
        ("synth-patients-zero", "--patients 0", ("--patients", "0"), "--patients", r"must be at least 1"),
        ("synth-seed-negative", "--seed -1", ("--seed=-1",), "--seed", r"non-negative"),
        ("synth-spacing-zero", "--spacing-mm 0", ("--spacing-mm", "0"), "--spacing-mm", r"must lie in"),
        ("synth-spacing-nan", "--spacing-mm nan", ("--spacing-mm", "nan"), "--spacing-mm", r"must lie in"),
        ("synth-settings-unknown", "--settings with an unknown name", ("--settings", "atlas"), "--settings",
         r"invalid choice"),
        ("synth-hubmap-with-training", "--hubmap-dir with the training settings", ("--hubmap-dir", "x"),
         "--hubmap-dir", r"only used by --settings stress")):
    STAGE.add(case_id, what, _bad_option(*extra, name=name), 2, pattern)


@STAGE.case("synth-hubmap-missing", "--settings stress with a folder lacking the HuBMAP models", 2, r"HuBMAP")
def _(e):
    return Setup(synth_argv(e.p("scenes"), "--settings", "stress", "--hubmap-dir", str(e.p("nowhere"))), "nowhere")


@STAGE.case("synth-out-is-file", "--out names an existing file", 2, r"file|not a folder|exists")
def _(e):
    return Setup(synth_argv(write_file(e.p("scenes"), "x\n")), "scenes")


STAGE.add("synth-out-uncreatable", "--out below a regular file",
          output_below_a_file("scenes", lambda e, out: synth_argv(out)), 4, CANNOT_CREATE)
