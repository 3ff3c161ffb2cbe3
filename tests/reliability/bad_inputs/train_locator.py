"""Bad inputs of `kidmesh train-locator`: no scenes, bad step counts, bad run folders."""
from __future__ import annotations

from pathlib import Path

from .common import CANNOT_CREATE, Setup, Stage, args_case, output_below_a_file, write_file

STAGE = Stage("train-locator")


def locator_argv(scenes: Path, out: Path, *extra: str) -> list[str]:
    """A command line on `scenes` writing to `out`; `extra` comes last, so its options win."""
    return ["train-locator", "--scenes", str(scenes), "--out", str(out), "--steps", "1", *extra]


@STAGE.case("train-locator-scenes-missing", "--scenes names a folder that does not exist", 2, r"no scenes.tsv")
def _(e):
    return Setup(locator_argv(e.p("nowhere"), e.p("run")), "nowhere")


@STAGE.case("train-locator-no-sheet", "--scenes names a folder without scenes.tsv", 2, r"no scenes.tsv")
def _(e):
    folder = e.p("empty")
    folder.mkdir()
    return Setup(locator_argv(folder, e.p("run")), "empty")


STAGE.add("train-locator-steps-zero", "--steps 0",
          args_case(lambda e: locator_argv(e.p("nowhere"), e.p("run"), "--steps", "0"), "--steps"), 2,
          r"at least 1")


@STAGE.case("train-locator-out-is-file", "--out names an existing file", 2, r"is a file")
def _(e):
    return Setup(locator_argv(e.p("nowhere"), write_file(e.p("run"), "x\n")), "run")


STAGE.add("train-locator-out-uncreatable", "--out below a regular file",
          output_below_a_file("run", lambda e, out: locator_argv(e.p("nowhere"), out)), 4, CANNOT_CREATE)
STAGE.add("train-locator-free-contrast-above-one", "--free-contrast 2 (a share)",
          args_case(lambda e: locator_argv(e.p("nowhere"), e.p("run"), "--free-contrast", "2"), "--free-contrast"), 2,
          r"must lie in \[0, 1\]")


@STAGE.case("train-locator-init-missing", "--init-from names a file that does not exist", 2,
            r"no such locator weights")
def _(e):
    return Setup(locator_argv(e.p("nowhere"), e.p("run"), "--init-from", str(e.p("gone.pt"))), "gone.pt")
STAGE.add("train-locator-learning-rate-negative", "--learning-rate -1",
          args_case(lambda e: locator_argv(e.p("nowhere"), e.p("run"), "--learning-rate=-1"), "--learning-rate"), 2,
          r"must lie in \(0, 1\)")
