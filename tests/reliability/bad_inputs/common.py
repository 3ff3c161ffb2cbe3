"""The case type of the bad-input table and the helpers the builders of every stage share.

A builder takes the case's `Env` (an empty folder and the shared valid assets), writes its bad
input there and returns a `Setup`: the argv after `kidmesh` and the input name the message must
give. Each stage module registers its cases on one `Stage`.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from reliability_assets import Assets

RNG_BYTES = np.random.default_rng(12345).integers(0, 256, 4096, dtype=np.uint8).tobytes()
BLOCKER = "somefile"                    # the regular file that an uncreatable output lies below
CANNOT_CREATE = r"cannot create|not writable|cannot write"


@dataclass(frozen=True)
class Setup:
    """What a builder returns: the argv after `kidmesh` and the input name the message must give."""

    argv: list[str]
    name: str


@dataclass
class Env:
    """The case's empty folder and the shared valid assets."""

    tmp: Path
    assets: Assets

    def p(self, name: str) -> Path:
        return self.tmp / name


Build = Callable[[Env], Setup]
InputBuilder = Callable[[Env], Path]


@dataclass(frozen=True)
class Case:
    id: str
    command: str
    what: str
    build: Build
    code: int
    pattern: str
    xfail: str | None = None
    slow: bool = False      # over ~20 s of wall time on the shared 2-core VM


@dataclass
class Stage:
    """The cases of one subcommand, in the order they are registered."""

    command: str
    cases: list[Case] = field(default_factory=list)

    def add(self, id: str, what: str, build: Build, code: int, pattern: str, xfail: str | None = None,
            slow: bool = False) -> None:
        self.cases.append(Case(id, self.command, what, build, code, pattern, xfail, slow))

    def case(self, id: str, what: str, code: int, pattern: str, xfail: str | None = None,
             slow: bool = False) -> Callable[[Build], Build]:
        """Decorator form of `add` for a builder written as a function."""
        def register(build: Build) -> Build:
            self.add(id, what, build, code, pattern, xfail, slow)
            return build
        return register


# ------------------------------------------------------------------------------ files

def write_file(path: Path, content: bytes | str) -> Path:
    """Write `content` (bytes as they are, text with the default encoding) to `path`; returns it."""
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        path.write_text(content)
    return path


def file_with(name: str, content: bytes | str) -> InputBuilder:
    """A builder of the file `name` in the case's folder holding `content`."""
    def build(e: Env) -> Path:
        return write_file(e.p(name), content)
    return build


def absent(name: str) -> InputBuilder:
    """A builder of the path `name` in the case's folder, left absent."""
    def build(e: Env) -> Path:
        return e.p(name)
    return build


def deleted(path: Path) -> None:
    path.unlink()


def overwritten_with(content: bytes | str) -> Callable[[Path], object]:
    """A damage that replaces a file's content by `content`."""
    return lambda path: write_file(path, content)


def below_a_file(e: Env, leaf: str) -> Path:
    """`<case>/somefile/<leaf>`, where `somefile` is a regular file: it can never be created."""
    return write_file(e.p(BLOCKER), "x\n") / leaf


def output_below_a_file(leaf: str, argv_of: Callable[[Env, Path], list[str]]) -> Build:
    """A builder of the argv `argv_of(e, out)` whose output `out` lies below a regular file."""
    def build(e: Env) -> Setup:
        return Setup(argv_of(e, below_a_file(e, leaf)), BLOCKER)
    return build


# ------------------------------------------------------------------------------ case builders

def input_case(make_input: InputBuilder, argv_of: Callable[[Env, Path], list[str]]) -> Build:
    """A builder running `argv_of(e, path)` on the input `make_input` writes; the message must name it."""
    def build(e: Env) -> Setup:
        path = make_input(e)
        return Setup(argv_of(e, path), path.name)
    return build


def args_case(argv_of: Callable[[Env], list[str]], name: str) -> Build:
    """A builder of a bad command line on valid inputs; the message must name `name`."""
    def build(e: Env) -> Setup:
        return Setup(argv_of(e), name)
    return build


# ------------------------------------------------------------------------------ valid inputs

def valid_image(e: Env, name: str = "image.nii.gz") -> Path:
    return e.assets.copy("image", e.p(name))


def valid_surface(e: Env, name: str) -> Path:
    return e.assets.copy("surface", e.p(name))


def valid_mesh_dir(e: Env) -> Path:
    return e.assets.copy("mesh_dir", e.p("mesh"))


def valid_results(e: Env) -> Path:
    return e.assets.copy("results_dir", e.p("results"))
