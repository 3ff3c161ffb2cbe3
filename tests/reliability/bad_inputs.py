"""The bad-input table: every `kidmesh` subcommand against the messy inputs of clinical research.

Each `Case` builds its bad input in an empty folder and names the command line to run. The
contract every case is judged by (`judge`):

  * the exit code is the documented one (foundation/errors.py: 1 not acceptable, 2 bad input,
    3 computation failed, 4 environment);
  * stderr holds exactly ONE error message (one `<prog>: error:` line, possibly followed by
    indented reason lines) that matches the case's pattern and names the bad input;
  * no traceback;
  * nothing on disk changed: no output file or folder, no `*.partial` leftover, no input touched.

`run_case` runs the command in-process through `kidmesh.cli.main` (fast: the heavy imports are
paid once per process); `tests/reliability/test_bad_inputs.py` runs the table under pytest and
`benchmarks/bad_inputs_table.py` writes it as markdown. A case with `xfail` documents a defect
of the module under test (the reason says what is wrong; the test is a strict xfail).
"""
from __future__ import annotations

import contextlib
import io
import os
import re
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from reliability_assets import (CENTRE_MM, SHAPE, Assets, ellipsoid_volume, grid_affine, icosphere,
                                write_json, write_nifti, write_sheet)

RNG_BYTES = np.random.default_rng(12345).integers(0, 256, 4096, dtype=np.uint8).tobytes()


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


@dataclass(frozen=True)
class Case:
    id: str
    command: str
    what: str
    build: Callable[[Env], Setup]
    code: int
    pattern: str
    xfail: str | None = None
    slow: bool = False      # over ~20 s of wall time on the shared 2-core VM


@dataclass
class Outcome:
    code: int | None
    stdout: str
    stderr: str
    crash: str | None = None           # the traceback of an exception that escaped main()
    changed: list[str] = field(default_factory=list)

    def error_lines(self) -> list[str]:
        return [ln for ln in self.stderr.splitlines() if re.match(r"^kidmesh( \S+)?: error: ", ln)]

    def message(self) -> str:
        """The error line and the indented reason lines after it."""
        lines = self.stderr.splitlines()
        for i, ln in enumerate(lines):
            if re.match(r"^kidmesh( \S+)?: error: ", ln):
                more = []
                for m in lines[i + 1:]:
                    if not m.startswith("  "):
                        break
                    more.append(m)
                return "\n".join([ln] + more)
        return ""


CASES: list[Case] = []


def case(id: str, command: str, what: str, code: int, pattern: str, xfail: str | None = None, slow: bool = False):
    def register(build: Callable[[Env], Setup]) -> Callable[[Env], Setup]:
        CASES.append(Case(id, command, what, build, code, pattern, xfail, slow))
        return build
    return register


# ------------------------------------------------------------------------------ run and judge

def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    """Every file and folder below `root` -> (size, mtime_ns)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in dirnames + filenames:
            p = Path(dirpath) / name
            st = p.lstat()
            out[str(p.relative_to(root))] = (st.st_size if name in filenames else -1, st.st_mtime_ns)
    return out


def run_cli(argv: list[str]) -> Outcome:
    """`kidmesh.cli.main(argv)` with stdout/stderr captured; an escaping exception is a crash."""
    from kidmesh.cli import main

    out, err = io.StringIO(), io.StringIO()
    code, crash = None, None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(argv)
        except SystemExit as exc:   # argparse
            code = exc.code if isinstance(exc.code, int) else 1
        except Exception:           # noqa: BLE001 - this is what the table looks for
            crash = traceback.format_exc()
    return Outcome(code, out.getvalue(), err.getvalue(), crash)


def run_case(c: Case, tmp: Path, assets: Assets) -> tuple[Setup, Outcome]:
    tmp.mkdir(parents=True, exist_ok=True)
    setup = c.build(Env(tmp, assets))
    before = snapshot(tmp)
    outcome = run_cli(setup.argv)
    after = snapshot(tmp)
    outcome.changed = sorted({k for k in set(before) | set(after) if before.get(k) != after.get(k)})
    return setup, outcome


def judge(c: Case, setup: Setup, o: Outcome) -> list[str]:
    """The broken promises of one run (empty: the case passes)."""
    problems = []
    if o.crash is not None:
        last = o.crash.strip().splitlines()[-1]
        return [f"traceback: {last}"]
    if "Traceback (most recent call last)" in o.stderr:
        problems.append("traceback on stderr")
    if o.code != c.code:
        problems.append(f"exit code {o.code}, expected {c.code}")
    errors = o.error_lines()
    if len(errors) != 1:
        problems.append(f"{len(errors)} error lines on stderr, expected 1")
    message = o.message()
    if not re.search(c.pattern, message, flags=re.IGNORECASE | re.DOTALL):
        problems.append(f"message does not match /{c.pattern}/")
    if setup.name not in message:
        problems.append(f"message does not name {setup.name!r}")
    if o.changed:
        shown = ", ".join(o.changed[:4]) + (" ..." if len(o.changed) > 4 else "")
        problems.append(f"left output behind: {shown}")
    return problems


# ------------------------------------------------------------------------------ image files

def _image_file(e: Env, name: str = "image.nii.gz") -> Path:
    return e.assets.copy("image", e.p(name))


def _valid_bytes(e: Env) -> bytes:
    return e.assets.image.read_bytes()


def _png_bytes() -> bytes:
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    raw = b"".join(b"\0" + bytes([x * 60 % 256 for x in range(4)]) for _ in range(4))
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 8, 0, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))


def _modified_image(e: Env, change: Callable[[np.ndarray], np.ndarray], name="image.nii.gz") -> Path:
    image, _, affine = ellipsoid_volume()
    return write_nifti(e.p(name), change(image), affine)


def bad_missing(e):
    return e.p("missing.nii.gz")


def bad_empty(e):
    p = e.p("empty.nii.gz")
    p.write_bytes(b"")
    return p


def bad_truncated(e):
    p = e.p("truncated.nii.gz")
    p.write_bytes(_valid_bytes(e)[: len(_valid_bytes(e)) // 2])
    return p


def bad_random_gz(e):
    p = e.p("random.nii.gz")
    p.write_bytes(RNG_BYTES)
    return p


def bad_random_nii(e):
    p = e.p("random.nii")
    p.write_bytes(RNG_BYTES)
    return p


def bad_png(e):
    p = e.p("picture.nii.gz")
    p.write_bytes(_png_bytes())
    return p


def bad_text(e):
    p = e.p("notes.nii.gz")
    p.write_text("patient P001, MRU on 2024-03-01, see PACS\n" * 20)
    return p


def bad_gz_of_text(e):
    import gzip

    p = e.p("gzipped_text.nii.gz")
    with gzip.open(p, "wb") as fh:
        fh.write(b"this is not a NIfTI header at all\n" * 30)
    return p


def bad_folder(e):
    p = e.p("folder.nii.gz")
    p.mkdir()
    return p


def bad_suffix(e):
    p = e.p("scan.jpg")
    p.write_bytes(_png_bytes())
    return p


def bad_2d(e):
    image, _, affine = ellipsoid_volume()
    return write_nifti(e.p("slice2d.nii.gz"), image[:, :, 16].copy(), affine)


def bad_4d(e):
    image, _, affine = ellipsoid_volume()
    return write_nifti(e.p("series4d.nii.gz"), np.stack([image, image, image], axis=-1), affine)


def bad_nan(e):
    def change(a):
        a[3, 4, 5] = np.nan
        return a
    return _modified_image(e, change, "nan.nii.gz")


def bad_inf(e):
    def change(a):
        a[3, 4, 5] = np.inf
        return a
    return _modified_image(e, change, "inf.nii.gz")


def bad_constant(e):
    return _modified_image(e, lambda a: np.full_like(a, 250.0), "constant.nii.gz")


def bad_beyond_float32(e):
    return _modified_image(e, lambda a: a.astype(np.float64) * 1e300, "huge_values.nii.gz")


def bad_pixdim(value):
    def build(e):
        image, _, affine = ellipsoid_volume()
        return write_nifti(e.p("voxelsize.nii.gz"), image, affine, pixdim=(value, 2.0, 2.0), qform_code=0)
    return build


def bad_zero_column(e):
    image, _, affine = ellipsoid_volume()
    affine = affine.copy()
    affine[:3, 2] = 0.0
    return write_nifti(e.p("flat_affine.nii.gz"), image, affine, pixdim=(2.0, 2.0, 2.0), qform_code=0)


def bad_singular(e):
    image, _, affine = ellipsoid_volume()
    affine = affine.copy()
    affine[:3, 2] = affine[:3, 0]          # third axis parallel to the first
    return write_nifti(e.p("singular.nii.gz"), image, affine, pixdim=(2.0, 2.0, 2.0), qform_code=0)


def bad_no_orientation(e):
    image, _, affine = ellipsoid_volume()
    return write_nifti(e.p("no_orientation.nii.gz"), image, affine, sform_code=0, qform_code=0,
                       pixdim=(2.0, 2.0, 2.0))


def bad_huge_header(e):
    # 2048^3 float32 declared (32 GiB), 64 bytes present: must be refused from the header.
    return write_nifti(e.p("huge_header.nii.gz"), np.zeros(16, np.float32), grid_affine((2048,) * 3, 0.2),
                       shape=(2048, 2048, 2048), payload=bytes(64))


def bad_noise(e):
    rng = np.random.default_rng(7)
    noise = np.abs(100.0 + 30.0 * rng.standard_normal(SHAPE)).astype(np.float32)
    return write_nifti(e.p("noise.nii.gz"), noise, grid_affine())


def bad_rgb(e):
    import nibabel as nib

    rgb = np.zeros(SHAPE, dtype=[("R", "u1"), ("G", "u1"), ("B", "u1")])
    img = nib.Nifti1Image(rgb, grid_affine())
    p = e.p("colour.nii.gz")
    nib.save(img, p)
    return p


def bad_nrrd_text(e):
    p = e.p("scan.nrrd")
    p.write_text("NRRD0004\ntype: float\ndimension: 3\nsizes: 32 32\nencoding: raw\n\n")
    return p


IMAGE_CASES = [
    # (id, description, builder, code, pattern)
    ("missing", "image file does not exist", bad_missing, 2, r"not found"),
    ("empty", "empty file named .nii.gz", bad_empty, 2, r"corrupt|truncated|empty|not a readable"),
    ("truncated", "truncated .nii.gz (first half of a valid file)", bad_truncated, 2, r"truncated|corrupt"),
    ("random-gz", "random bytes named .nii.gz", bad_random_gz, 2, r"corrupt|not a readable|gzip"),
    ("random-nii", "random bytes named .nii", bad_random_nii, 2, r"not a readable|malformed|header|corrupt"),
    ("png", "a PNG picture renamed .nii.gz", bad_png, 2, r"corrupt|not a readable|gzip"),
    ("text", "a text note renamed .nii.gz", bad_text, 2, r"corrupt|not a readable|gzip"),
    ("gz-text", "gzip of a text file named .nii.gz", bad_gz_of_text, 2, r"not a readable|header|corrupt"),
    ("folder", "a folder named .nii.gz", bad_folder, 2, r"not a file"),
    ("suffix", "unsupported suffix (.jpg)", bad_suffix, 2, r"unsupported image format"),
    ("2d", "a 2-D image (one slice)", bad_2d, 2, r"not a 3-D|2-D"),
    ("4d", "a 4-D image (3 volumes)", bad_4d, 2, r"4-D"),
    ("nan", "one NaN voxel", bad_nan, 2, r"NaN"),
    ("inf", "one infinite voxel", bad_inf, 2, r"infinite"),
    ("constant", "constant intensities", bad_constant, 2, r"same intensity"),
    ("beyond-float32", "intensities of 1e300 (float64, beyond float32)", bad_beyond_float32, 2, r"float32 range"),
    ("pixdim-zero", "zero voxel size (pixdim)", bad_pixdim(0.0), 2, r"voxel size"),
    ("pixdim-negative", "negative voxel size (pixdim)", bad_pixdim(-2.0), 2, r"voxel size"),
    ("pixdim-nan", "NaN voxel size (pixdim)", bad_pixdim(np.nan), 2, r"voxel size"),
    ("affine-zero-axis", "sform with a zero axis (zero voxel size)", bad_zero_column, 2, r"zero voxel size|singular"),
    ("affine-singular", "singular sform (two parallel axes)", bad_singular, 2, r"singular"),
    ("no-orientation", "sform_code = qform_code = 0 (no orientation)", bad_no_orientation, 2, r"orientation"),
    ("huge-header", "header declares 2048^3 voxels (32 GiB), 64 bytes of data", bad_huge_header, 2,
     r"more than the limit"),
    ("rgb", "RGB voxels", bad_rgb, 2, r"voxel type|RGB|components"),
    ("nrrd-header", "NRRD header with 2 sizes for 3 dimensions, no data", bad_nrrd_text, 2,
     r"not a readable NRRD|cannot read"),
    ("noise", "pure noise, no bright kidney region", bad_noise, 3, r"no plausible"),
]


def _preprocess_argv(e: Env, image: Path) -> list[str]:
    return ["preprocess", "-i", str(image), "-o", str(e.p("out")), "--size", "32", "--spacing", "2"]


def _reconstruct_argv(e: Env, image: Path, *extra: str) -> list[str]:
    return ["reconstruct", "-i", str(image), "-o", str(e.p("out.vtp")), "--size", "32", "--spacing", "2", *extra]


def _image_case(command: str, builder):
    def build(e: Env) -> Setup:
        image = builder(e)
        argv = _preprocess_argv(e, image) if command == "preprocess" else _reconstruct_argv(e, image)
        return Setup(argv, image.name)
    return build


RECONSTRUCT_IMAGE_IDS = {"missing", "truncated", "random-gz", "png", "4d", "nan", "constant", "pixdim-zero",
                         "affine-singular", "huge-header", "noise"}
for _id, _what, _builder, _code, _pattern in IMAGE_CASES:
    CASES.append(Case(f"preprocess-{_id}", "preprocess", _what, _image_case("preprocess", _builder), _code, _pattern))
for _id, _what, _builder, _code, _pattern in IMAGE_CASES:
    if _id in RECONSTRUCT_IMAGE_IDS:
        CASES.append(Case(f"reconstruct-{_id}", "reconstruct", _what, _image_case("reconstruct", _builder),
                          _code, _pattern))


@case("preprocess-center-outside", "preprocess", "--center outside the image", 2, r"outside the image")
def _(e):
    image = _image_file(e)
    return Setup(_preprocess_argv(e, image) + ["--center=500,0,0"], image.name)


@case("preprocess-center-text", "preprocess", "--center that is not three numbers", 2, r"X,Y,Z")
def _(e):
    image = _image_file(e)
    return Setup(_preprocess_argv(e, image) + ["--center", "left kidney"], "--center")


@case("preprocess-spacing-zero", "preprocess", "--spacing 0", 2, r"positive")
def _(e):
    image = _image_file(e)
    return Setup(["preprocess", "-i", str(image), "-o", str(e.p("out")), "--spacing", "0"], "--spacing")


@case("preprocess-output-is-file", "preprocess", "-o names an existing file", 2, r"not a folder")
def _(e):
    image = _image_file(e)
    out = e.p("out")
    out.write_text("a file\n")
    return Setup(["preprocess", "-i", str(image), "-o", str(out), "--size", "32", "--spacing", "2"], "out")


@case("preprocess-output-uncreatable", "preprocess", "-o below a regular file (folder cannot be created)", 4,
      r"cannot create|not writable|cannot write")
def _(e):
    image = _image_file(e)
    blocker = e.p("somefile")
    blocker.write_text("x\n")
    return Setup(["preprocess", "-i", str(image), "-o", str(blocker / "out"), "--size", "32", "--spacing", "2"],
                 "somefile")


# ------------------------------------------------------------------------------ reconstruct

@case("reconstruct-output-suffix", "reconstruct", "-o with an unknown surface suffix (.txt)", 2, r"must end in")
def _(e):
    image = _image_file(e)
    return Setup(["reconstruct", "-i", str(image), "-o", str(e.p("surface.txt"))], "surface.txt")


@case("reconstruct-output-uncreatable", "reconstruct", "-o below a regular file", 4,
      r"cannot create|not writable|cannot write")
def _(e):
    image = _image_file(e)
    blocker = e.p("somefile")
    blocker.write_text("x\n")
    return Setup(["reconstruct", "-i", str(image), "-o", str(blocker / "out.vtp"), "--size", "32",
                  "--spacing", "2"], "somefile")


@case("reconstruct-weights-missing", "reconstruct", "--weights file does not exist", 2, r"no such weights")
def _(e):
    image = _image_file(e)
    return Setup(_reconstruct_argv(e, image, "--method", "kidmesh", "--weights", str(e.p("best.pt"))), "best.pt")


@case("reconstruct-weights-random", "reconstruct", "--weights of random bytes", 2, r"corrupt|truncated|not a")
def _(e):
    image = _image_file(e)
    w = e.p("random.pt")
    w.write_bytes(RNG_BYTES)
    return Setup(["reconstruct", "-i", str(image), "-o", str(e.p("out.vtp")), "--method", "kidmesh",
                  "--weights", str(w)], "random.pt")


@case("reconstruct-weights-foreign", "reconstruct", "--weights: a torch state dict of another model", 2,
      r"not a KidMesh weights file")
def _(e):
    import torch

    image = _image_file(e)
    w = e.p("foreign.pt")
    torch.save(torch.nn.Linear(3, 2).state_dict(), w)
    return Setup(["reconstruct", "-i", str(image), "-o", str(e.p("out.vtp")), "--method", "kidmesh",
                  "--weights", str(w)], "foreign.pt")


@case("reconstruct-weights-wrong-shapes", "reconstruct",
      "--weights: a KidMesh record whose tensors have other shapes (another architecture)", 2,
      r"do not fit|shape|mismatch")
def _(e):
    image = _image_file(e)
    w = e.assets.copy("wrong_shape_weights", e.p("other_arch.pt"))
    return Setup(["reconstruct", "-i", str(image), "-o", str(e.p("out.vtp")), "--method", "kidmesh",
                  "--weights", str(w)], "other_arch.pt")


# ------------------------------------------------------------------------------ surfaces

def _write_poly(path: Path, vertices: np.ndarray, faces: np.ndarray) -> Path:
    """Write with pyvista directly (write_surface refuses NaN, which is the point of some cases)."""
    import pyvista as pv

    pv.PolyData.from_regular_faces(np.asarray(vertices, float), np.asarray(faces, np.int64)).save(path)
    return path


def surf_missing(e):
    return e.p("missing.vtp")


def surf_not_mesh(e):
    p = e.p("notes.vtp")
    p.write_text("surface exported from the viewer failed\n")
    return p


def surf_empty(e):
    p = e.p("empty.vtp")
    p.write_bytes(b"")
    return p


def surf_nan(e):
    v, f = icosphere()
    v[5] = np.nan
    return _write_poly(e.p("nan.vtp"), v, f)


def surf_lines(e):
    import pyvista as pv

    p = e.p("centerline.vtp")
    pv.lines_from_points(np.c_[np.linspace(0, 10, 20), np.zeros(20), np.zeros(20)]).save(p)
    return p


def surf_open(e):
    v, f = icosphere()
    return _write_poly(e.p("open.vtp"), v, f[3:])


def surf_nonmanifold(e):
    v, f = icosphere()
    a, b = f[0, 0], f[0, 1]
    v2 = np.vstack([v, v[[a, b]].mean(axis=0) + [0.0, 0.0, 20.0]])
    return _write_poly(e.p("nonmanifold.vtp"), v2, np.vstack([f, [a, b, len(v)], [b, a, len(v)]]))


def surf_two_components(e):
    v1, f1 = icosphere(8.0, CENTRE_MM)
    v2, f2 = icosphere(5.0, (CENTRE_MM[0] + 30, CENTRE_MM[1], CENTRE_MM[2]))
    return _write_poly(e.p("two_kidneys.vtp"), np.vstack([v1, v2]), np.vstack([f1, f2 + len(v1)]))


def surf_inside_out(e):
    v, f = icosphere()
    return _write_poly(e.p("inside_out.vtp"), v, f[:, ::-1])


def surf_self_intersecting(e):
    v, f = icosphere(8.0, CENTRE_MM, subdivisions=2)
    # push one vertex straight through the opposite side of the sphere
    top = int(np.argmax(v[:, 2]))
    v[top] = np.asarray(CENTRE_MM) + [0.0, 0.0, -12.0]
    return _write_poly(e.p("self_intersecting.vtp"), v, f)


def surf_degenerate(e):
    v, f = icosphere()
    a, b = f[0, 0], f[0, 1]
    v[b] = v[a]                            # collapse an edge: zero-area faces, coincident vertices
    return _write_poly(e.p("degenerate.vtp"), v, f)


def surf_metres(e):
    v, f = icosphere(8.0, (60.0, -40.0, 30.0))
    return _write_poly(e.p("in_metres.vtp"), v * 1e-3, f)


SURFACE_CASES_VALIDATE = [
    ("missing", "surface file does not exist", surf_missing, 2, r"does not exist|no such"),
    ("not-a-mesh", "a text file named .vtp", surf_not_mesh, 2, r"cannot read|not a"),
    ("empty", "an empty .vtp file", surf_empty, 2, r"empty|cannot read"),
    ("nan", "a vertex with NaN coordinates", surf_nan, 2, r"NaN"),
    ("lines", "a polyline (centerline) instead of a surface", surf_lines, 2, r"no polygons|lines|no surface"),
    ("open", "an open surface (three faces removed)", surf_open, 1, r"not closed|boundary|open|watertight"),
    ("nonmanifold", "an edge shared by four faces", surf_nonmanifold, 1, r"manifold"),
    ("two-components", "two disjoint closed components", surf_two_components, 1, r"component"),
    ("inside-out", "inward-oriented (inside-out) faces", surf_inside_out, 1, r"inward|outward|orient"),
    ("self-intersecting", "a vertex pushed through the opposite wall", surf_self_intersecting, 1,
     r"self-intersect|intersect"),
    ("degenerate", "an edge collapsed: zero-area faces", surf_degenerate, 1, r"degenerate"),
    ("metres", "a 16 mm sphere written in metres", surf_metres, 1, r"metres"),
]


def _validate_case(builder):
    def build(e):
        s = builder(e)
        return Setup(["validate", "-i", str(s)], s.name)
    return build


VALIDATE_XFAIL: dict[str, str] = {}
for _id, _what, _builder, _code, _pattern in SURFACE_CASES_VALIDATE:
    CASES.append(Case(f"validate-{_id}", "validate", _what, _validate_case(_builder), _code, _pattern,
                      VALIDATE_XFAIL.get(_id)))


@case("validate-repair-without-output", "validate", "--repair without -o", 2, r"needs -o")
def _(e):
    s = e.assets.copy("surface", e.p("s.vtp"))
    return Setup(["validate", "-i", str(s), "--repair"], "--repair")


@case("validate-json-uncreatable", "validate", "--json below a regular file", 4,
      r"cannot create|not writable|cannot write")
def _(e):
    s = e.assets.copy("surface", e.p("s.vtp"))
    blocker = e.p("somefile")
    blocker.write_text("x\n")
    return Setup(["validate", "-i", str(s), "--json", str(blocker / "report.json")], "somefile")


# mesh: the same readers, then the flow-domain checks
MESH_SURFACE_IDS = {"missing", "not-a-mesh", "nan", "open", "inside-out", "two-components", "metres"}


def _mesh_case(builder):
    def build(e):
        s = builder(e)
        return Setup(["mesh", "-i", str(s), "-o", str(e.p("meshdir"))], s.name)
    return build


for _id, _what, _builder, _code, _pattern in SURFACE_CASES_VALIDATE:
    if _id in MESH_SURFACE_IDS:
        CASES.append(Case(f"mesh-{_id}", "mesh", _what, _mesh_case(_builder), _code, _pattern))


@case("mesh-sphere-no-tube", "mesh", "a closed sphere with no tubular end (no ureter to cut)", 3,
      r"ball\.vtp: .*(tub|end|outlet|ureter)")
def _(e):
    s = _write_poly(e.p("ball.vtp"), *icosphere(5.0, subdivisions=2))
    return Setup(["mesh", "-i", str(s), "-o", str(e.p("meshdir"))], "ball.vtp")


@case("mesh-landmark-far", "mesh", "--outlet landmark 100 mm from the surface", 2, r"landmark|far|distance")
def _(e):
    s = e.assets.copy("surface", e.p("ball.vtp"))
    return Setup(["mesh", "-i", str(s), "-o", str(e.p("meshdir")), "--outlet=102,1,-1"], "outlet")


@case("mesh-edge-zero", "mesh", "--edge-mm 0", 2, r"edge-mm")
def _(e):
    s = e.assets.copy("surface", e.p("ball.vtp"))
    return Setup(["mesh", "-i", str(s), "-o", str(e.p("meshdir")), "--edge-mm", "0"], "--edge-mm")


@case("mesh-output-is-file", "mesh", "-o names an existing file", 2, r"not a folder")
def _(e):
    s = e.assets.copy("surface", e.p("ball.vtp"))
    out = e.p("meshdir")
    out.write_text("x\n")
    return Setup(["mesh", "-i", str(s), "-o", str(out)], "meshdir")


# ------------------------------------------------------------------------------ evaluate

def _evaluate_argv(pred: Path, truth: Path, *extra: str) -> list[str]:
    return ["evaluate", "--pred", str(pred), "--truth", str(truth), "--samples", "2000", *extra]


def _eval_case(builder):
    def build(e):
        truth = e.assets.copy("surface", e.p("truth.vtp"))
        pred = builder(e)
        return Setup(_evaluate_argv(pred, truth), pred.name)
    return build


for _id, _what, _builder, _code, _pattern in SURFACE_CASES_VALIDATE:
    if _id in {"missing", "not-a-mesh", "empty", "nan", "lines"}:
        CASES.append(Case(f"evaluate-{_id}", "evaluate", _what, _eval_case(_builder), _code,
                          _pattern.replace("does not exist|", "does not exist|no such|")))


@case("evaluate-metres", "evaluate", "prediction in metres (truth in mm)", 2, r"metres")
def _(e):
    v, f = icosphere(8.0, (60.0, -40.0, 30.0))
    truth = _write_poly(e.p("truth.vtp"), v, f)
    pred = _write_poly(e.p("pred_m.vtp"), v * 1e-3, f)
    return Setup(_evaluate_argv(pred, truth), "pred_m.vtp")


@case("evaluate-metres-near-origin", "evaluate", "prediction in metres, kidney near the world origin", 2,
      r"metres|unit")
def _(e):
    truth = e.assets.copy("surface", e.p("truth.vtp"))
    v, f = icosphere(8.0, CENTRE_MM, subdivisions=3)
    pred = _write_poly(e.p("pred_m.vtp"), v * 1e-3, f)
    return Setup(_evaluate_argv(pred, truth), "pred_m.vtp")


@case("evaluate-both-in-metres", "evaluate", "prediction and truth both in metres (every distance would be m)", 2,
      r"metres")
def _(e):
    v, f = icosphere(8.0, CENTRE_MM, subdivisions=3)
    truth = _write_poly(e.p("truth_m.vtp"), v * 1e-3, f)
    pred = _write_poly(e.p("pred_m.vtp"), v * 1.05e-3, f)
    return Setup(_evaluate_argv(pred, truth), "pred_m.vtp")


def _mask_case(change: Callable[[np.ndarray], np.ndarray], name: str, *extra: str):
    def build(e):
        truth = e.assets.copy("surface", e.p("truth.vtp"))
        _, mask, affine = ellipsoid_volume()
        m = write_nifti(e.p(name), change(mask), affine)
        return Setup(_evaluate_argv(truth, truth, "--mask", str(m), *extra), name)
    return build


CASES += [
    Case("evaluate-mask-empty", "evaluate", "reference mask with no foreground", _mask_case(np.zeros_like, "empty_mask.nii.gz"),
         2, r"empty"),
    Case("evaluate-mask-full", "evaluate", "reference mask foreground everywhere",
         _mask_case(np.ones_like, "full_mask.nii.gz"), 2, r"foreground everywhere"),
    Case("evaluate-mask-nonbinary", "evaluate", "mask with labels 0, 1, 2 (multi-label, no --label)",
         _mask_case(lambda m: (m + (np.arange(m.size).reshape(m.shape) % 7 == 0) * m).astype(np.uint8),
                    "labels.nii.gz"), 2, r"not binary"),
    Case("evaluate-mask-probability", "evaluate", "a probability map (float 0..1) as mask",
         _mask_case(lambda m: (0.8 * m + 0.1).astype(np.float32), "probability.nii.gz"), 2, r"non-integer"),
    Case("evaluate-mask-label-absent", "evaluate", "--label 5 absent from the segmentation",
         _mask_case(lambda m: m, "seg.nii.gz", "--label", "5"), 2, r"does not occur"),
]


@case("evaluate-mask-wrong-grid", "evaluate", "mask whose grid lies 500 mm away from both surfaces", 2,
      r"grid|overlap|outside|mask")
def _(e):
    truth = e.assets.copy("surface", e.p("truth.vtp"))
    _, mask, affine = ellipsoid_volume()
    affine = affine.copy()
    affine[:3, 3] += 500.0
    m = write_nifti(e.p("other_scan_mask.nii.gz"), mask, affine)
    return Setup(_evaluate_argv(truth, truth, "--mask", str(m)), "other_scan_mask.nii.gz")


@case("evaluate-samples-too-few", "evaluate", "--samples 10", 2, r"--samples")
def _(e):
    truth = e.assets.copy("surface", e.p("truth.vtp"))
    return Setup(["evaluate", "--pred", str(truth), "--truth", str(truth), "--samples", "10"], "--samples")


@case("evaluate-label-without-mask", "evaluate", "--label without --mask", 2, r"--label needs --mask")
def _(e):
    truth = e.assets.copy("surface", e.p("truth.vtp"))
    return Setup(_evaluate_argv(truth, truth, "--label", "1"), "--label")


@case("evaluate-json-uncreatable", "evaluate", "--json below a regular file", 4,
      r"cannot create|not writable|cannot write")
def _(e):
    truth = e.assets.copy("surface", e.p("truth.vtp"))
    blocker = e.p("somefile")
    blocker.write_text("x\n")
    return Setup(_evaluate_argv(truth, truth, "--json", str(blocker / "m.json")), "somefile")


# ------------------------------------------------------------------------------ mesh directories (solve)

def _mesh_dir(e: Env) -> Path:
    return e.assets.copy("mesh_dir", e.p("mesh"))


def _faces_json(mesh: Path) -> dict:
    import json

    return json.loads((mesh / "faces.json").read_text())


def _solve_argv(e: Env, mesh: Path, *extra: str) -> list[str]:
    return ["solve", "-m", str(mesh), "-o", str(e.p("results")), *extra]


def _edit_faces(change: Callable[[dict], None]):
    def build(e):
        mesh = _mesh_dir(e)
        record = _faces_json(mesh)
        change(record)
        write_json(mesh / "faces.json", record)
        return Setup(_solve_argv(e, mesh), "faces.json")
    return build


def _roles(mapping: dict[str, str]):
    def change(record):
        for f in record["faces"]:
            f["role"] = mapping.get(f["name"], f["role"])
    return change


def _edit_volume(change: Callable[[object], None], name: str = "mesh-complete.mesh.vtu"):
    def build(e):
        import pyvista as pv

        mesh = _mesh_dir(e)
        grid = pv.read(mesh / "mesh-complete.mesh.vtu")
        change(grid)
        grid.save(mesh / "mesh-complete.mesh.vtu")
        return Setup(_solve_argv(e, mesh), name)
    return build


def _edit_exterior(change: Callable[[object], None]):
    def build(e):
        import pyvista as pv

        mesh = _mesh_dir(e)
        ext = pv.read(mesh / "mesh-complete.exterior.vtp")
        change(ext)
        ext.save(mesh / "mesh-complete.exterior.vtp")
        return Setup(_solve_argv(e, mesh), "mesh-complete.exterior.vtp")
    return build


def _invert_some(grid):
    import pyvista as pv

    cells = grid.cells.reshape(-1, 5).copy()
    cells[:5, [2, 3]] = cells[:5, [3, 2]]
    new = pv.UnstructuredGrid(cells.ravel(), grid.celltypes, grid.points)
    for k, v in grid.point_data.items():
        new.point_data[k] = v
    for k, v in grid.cell_data.items():
        new.cell_data[k] = v
    grid.copy_from(new)


def _nan_point(grid):
    pts = np.asarray(grid.points).copy()
    pts[7] = np.nan
    grid.points = pts


def _shift_ids(by: int):
    def change(ext):
        ids = np.asarray(ext.point_data["GlobalNodeID"]).copy()
        ext.point_data["GlobalNodeID"] = (ids + by).astype(np.int32)
    return change


def _permute_ids(ext):
    ids = np.asarray(ext.point_data["GlobalNodeID"]).copy()
    ext.point_data["GlobalNodeID"] = np.roll(ids, 1).astype(np.int32)


def _unknown_face_id(ext):
    ids = np.asarray(ext.cell_data["ModelFaceID"]).copy()
    ids[0] = 99
    ext.cell_data["ModelFaceID"] = ids.astype(np.int32)


@case("solve-meshdir-missing", "solve", "mesh directory does not exist", 2, r"does not exist")
def _(e):
    return Setup(_solve_argv(e, e.p("no_mesh")), "no_mesh")


@case("solve-faces-json-missing", "solve", "mesh directory without faces.json", 2, r"missing faces.json")
def _(e):
    mesh = _mesh_dir(e)
    (mesh / "faces.json").unlink()
    return Setup(_solve_argv(e, mesh), "faces.json")


@case("solve-faces-json-not-json", "solve", "faces.json is not JSON", 2, r"not valid JSON")
def _(e):
    mesh = _mesh_dir(e)
    (mesh / "faces.json").write_text("{'faces': [wall, inlet, outlet]")
    return Setup(_solve_argv(e, mesh), "faces.json")


@case("solve-faces-json-binary", "solve", "faces.json holds binary bytes (not UTF-8)", 2, r"not valid JSON|read")
def _(e):
    mesh = _mesh_dir(e)
    (mesh / "faces.json").write_bytes(RNG_BYTES)
    return Setup(_solve_argv(e, mesh), "faces.json")


CASES += [
    Case("solve-faces-empty", "solve", "faces.json with an empty faces list",
         _edit_faces(lambda r: r.update(faces=[])), 2, r"non-empty 'faces'"),
    Case("solve-role-unknown", "solve", "a face with role 'exit'",
         _edit_faces(_roles({"outlet": "exit"})), 2, r"unknown role"),
    Case("solve-no-inlet", "solve", "no face with role inlet", _edit_faces(_roles({"inlet": "wall"})), 2,
         r"no face with role 'inlet'"),
    Case("solve-no-outlet", "solve", "no face with role outlet", _edit_faces(_roles({"outlet": "wall"})), 2,
         r"no face with role 'outlet'"),
    Case("solve-units-metres", "solve", "faces.json says units m", _edit_faces(lambda r: r.update(units="m")), 2,
         r"units must be 'mm'"),
    Case("solve-face-id-duplicate", "solve", "two faces with the same id",
         _edit_faces(lambda r: r["faces"][2].update(id=r["faces"][1]["id"])), 2, r"unique"),
    Case("solve-face-name-unsafe", "solve", "a face named '../inlet'",
         _edit_faces(lambda r: r["faces"][1].update(name="../inlet")), 2, r"unsafe"),
    Case("solve-face-key-missing", "solve", "a face without 'role'",
         _edit_faces(lambda r: r["faces"][1].pop("role")), 2, r"must have the keys"),
    Case("solve-inverted-tets", "solve", "five inverted tetrahedra", _edit_volume(_invert_some), 2, r"inverted"),
    Case("solve-nan-coordinates", "solve", "a NaN node coordinate in the volume mesh", _edit_volume(_nan_point), 2,
         r"NaN"),
    Case("solve-globalnodeid-out-of-range", "solve", "exterior GlobalNodeID shifted past the last node",
         _edit_exterior(_shift_ids(10_000)), 2, r"GlobalNodeID"),
    Case("solve-globalnodeid-mismatch", "solve", "exterior GlobalNodeID permuted (wrong nodes)",
         _edit_exterior(_permute_ids), 2, r"not a boundary face|GlobalNodeID"),
    Case("solve-modelfaceid-unknown", "solve", "exterior ModelFaceID 99 not in faces.json",
         _edit_exterior(_unknown_face_id), 2, r"ModelFaceID"),
]


@case("solve-volume-missing", "solve", "mesh-complete.mesh.vtu missing", 2, r"missing file")
def _(e):
    mesh = _mesh_dir(e)
    (mesh / "mesh-complete.mesh.vtu").unlink()
    return Setup(_solve_argv(e, mesh), "mesh-complete.mesh.vtu")


@case("solve-volume-garbage", "solve", "mesh-complete.mesh.vtu is random bytes", 2, r"cannot read|not a valid")
def _(e):
    mesh = _mesh_dir(e)
    (mesh / "mesh-complete.mesh.vtu").write_bytes(RNG_BYTES)
    return Setup(_solve_argv(e, mesh), "mesh-complete.mesh.vtu")


def _solve_args_case(*extra: str, name: str):
    def build(e):
        return Setup(_solve_argv(e, _mesh_dir(e), *extra), name)
    return build


CASES += [
    Case("solve-viscosity-negative", "solve", "--viscosity -0.002", _solve_args_case("--viscosity=-0.002", name="viscosity"),
         2, r"positive"),
    Case("solve-viscosity-zero", "solve", "--viscosity 0", _solve_args_case("--viscosity", "0", name="viscosity"),
         2, r"positive"),
    Case("solve-viscosity-nan", "solve", "--viscosity nan", _solve_args_case("--viscosity", "nan", name="viscosity"),
         2, r"finite"),
    Case("solve-density-negative", "solve", "--density -1050", _solve_args_case("--density=-1050", name="density"),
         2, r"positive"),
    Case("solve-flow-zero", "solve", "--flow-rate 0", _solve_args_case("--flow-rate", "0", name="flow rate"),
         2, r"positive"),
    Case("solve-flow-negative", "solve", "--flow-rate -1", _solve_args_case("--flow-rate=-1", name="flow rate"),
         2, r"positive"),
    Case("solve-flow-inf", "solve", "--flow-rate inf", _solve_args_case("--flow-rate", "inf", name="flow rate"),
         2, r"finite"),
    Case("solve-flow-and-velocity", "solve", "both --flow-rate and --inlet-velocity",
         _solve_args_case("--flow-rate", "1", "--inlet-velocity", "1e-4", name="--flow-rate"), 2, r"not allowed with"),
    Case("solve-resistance-negative", "solve", "--outlet-resistance -5",
         _solve_args_case("--outlet-resistance=-5", name="outlet resistance"), 2, r"non-negative"),
]


@case("solve-output-inside-mesh", "solve", "-o inside the mesh directory", 2, r"must not be the mesh directory")
def _(e):
    mesh = _mesh_dir(e)
    return Setup(["solve", "-m", str(mesh), "-o", str(mesh / "results")], "results")


@case("solve-output-is-file", "solve", "-o names an existing file", 2, r"not a folder")
def _(e):
    mesh = _mesh_dir(e)
    out = e.p("results")
    out.write_text("x\n")
    return Setup(["solve", "-m", str(mesh), "-o", str(out)], "results")


@case("solve-output-uncreatable", "solve", "-o below a regular file", 4, r"cannot create|not writable|cannot write")
def _(e):
    mesh = _mesh_dir(e)
    blocker = e.p("somefile")
    blocker.write_text("x\n")
    return Setup(["solve", "-m", str(mesh), "-o", str(blocker / "results")], "somefile")


# ------------------------------------------------------------------------------ report

def _report_argv(e: Env, pre_res: Path, pre_mesh: Path, *extra: str) -> list[str]:
    return ["report", "--patient", "P001", "--pre-results", str(pre_res), "--pre-mesh", str(pre_mesh),
            "--post-results", str(pre_res), "--post-mesh", str(pre_mesh), "-o", str(e.p("report.html")), *extra]


@case("report-results-missing", "report", "results folder does not exist", 2, r"missing required input")
def _(e):
    mesh = _mesh_dir(e)
    return Setup(_report_argv(e, e.p("no_results"), mesh), "no_results")


def _report_summary_case(change: Callable[[dict], object]):
    def build(e):
        import json

        mesh = _mesh_dir(e)
        res = e.assets.copy("results_dir", e.p("results"))
        record = json.loads((res / "summary.json").read_text())
        new = change(record)
        text = new if isinstance(new, str) else json.dumps(record)
        (res / "summary.json").write_text(text)
        return Setup(_report_argv(e, res, mesh), "summary.json")
    return build


CASES += [
    Case("report-summary-no-pressure", "report", "summary.json without pressure_drop_Pa",
         _report_summary_case(lambda r: r.pop("pressure_drop_Pa")), 2, r"pressure_drop_Pa"),
    Case("report-summary-no-faces", "report", "summary.json without faces",
         _report_summary_case(lambda r: r.pop("faces")), 2, r"'faces'"),
    Case("report-summary-not-json", "report", "summary.json truncated mid-way",
         _report_summary_case(lambda r: '{"pressure_drop_Pa": 0.2, "fa'), 2, r"not valid JSON"),
    Case("report-summary-list", "report", "summary.json holds a list",
         _report_summary_case(lambda r: "[1, 2, 3]"), 2, r"JSON object"),
]


@case("report-wall-missing", "report", "results folder without wall.vtp", 2, r"missing required input")
def _(e):
    mesh = _mesh_dir(e)
    res = e.assets.copy("results_dir", e.p("results"))
    (res / "wall.vtp").unlink()
    return Setup(_report_argv(e, res, mesh), "wall.vtp")


@case("report-result-garbage", "report", "result.vtu is random bytes", 2, r"cannot read")
def _(e):
    mesh = _mesh_dir(e)
    res = e.assets.copy("results_dir", e.p("results"))
    (res / "result.vtu").write_bytes(RNG_BYTES)
    return Setup(_report_argv(e, res, mesh), "result.vtu")


@case("report-no-patient", "report", "no --patient and no --cohort", 2, r"--patient is required")
def _(e):
    mesh = _mesh_dir(e)
    res = e.assets.copy("results_dir", e.p("results"))
    return Setup(["report", "--pre-results", str(res), "--pre-mesh", str(mesh), "-o", str(e.p("r.html"))],
                 "--patient")


@case("report-sweep-malformed", "report", "--sweep without key=value pairs", 2, r"key=value")
def _(e):
    mesh = _mesh_dir(e)
    res = e.assets.copy("results_dir", e.p("results"))
    return Setup(_report_argv(e, res, mesh, "--sweep", "viscosity0.0018"), "viscosity0.0018")


@case("report-cohort-summary-missing", "report", "--cohort with a summary that does not exist", 2,
      r"missing|not found|does not exist")
def _(e):
    return Setup(["report", "--cohort", "--summary", f"P001:pre:{e.p('gone/summary.json')}", "-o",
                  str(e.p("cohort.tsv"))], "summary.json")


# ------------------------------------------------------------------------------ phantom

def _phantom_argv(out: Path, *extra: str) -> list[str]:
    return ["phantom", "--out", str(out), "--patients", "1", "--seed", "1", "--size", "32", "--voxel-mm", "4",
            *extra]


@case("phantom-patients-zero", "phantom", "--patients 0", 2, r"--patients must be at least 1")
def _(e):
    return Setup(["phantom", "--out", str(e.p("cohort")), "--patients", "0", "--seed", "1"], "--patients")


@case("phantom-seed-negative", "phantom", "--seed -1", 2, r"--seed")
def _(e):
    return Setup(["phantom", "--out", str(e.p("cohort")), "--patients", "1", "--seed=-1"], "--seed")


@case("phantom-voxel-negative", "phantom", "--voxel-mm -1", 2, r"voxel")
def _(e):
    return Setup(["phantom", "--out", str(e.p("cohort")), "--patients", "1", "--seed", "1", "--voxel-mm=-1"],
                 "voxel")


@case("phantom-split-malformed", "phantom", "--split with two numbers", 2, r"three comma-separated")
def _(e):
    return Setup(_phantom_argv(e.p("cohort"), "--split", "0.8,0.2"), "--split")


@case("phantom-out-is-file", "phantom", "--out names an existing file", 2, r"file|not a folder|exists")
def _(e):
    out = e.p("cohort")
    out.write_text("x\n")
    return Setup(_phantom_argv(out), "cohort")


@case("phantom-out-uncreatable", "phantom", "--out below a regular file", 4, r"cannot create|not writable|cannot write")
def _(e):
    blocker = e.p("somefile")
    blocker.write_text("x\n")
    return Setup(_phantom_argv(blocker / "cohort"), "somefile")


# ------------------------------------------------------------------------------ train

def _train_argv(e: Env, data: Path, *extra: str) -> list[str]:
    return ["train", "--data", str(data), "--out", str(e.p("run")), "--config", str(e.assets.config),
            "--device", "cpu", "--no-progress", *extra]


def _sheet_case(edit: Callable[[list[dict]], None], name: str = "patients.tsv"):
    def build(e):
        data = e.assets.data_dir(e.p("data"), with_sheet=False)
        rows = [{"patient": f"p{k}", "stage": "pre", "image": f"p{k}/pre/image.nii.gz",
                 "mask": f"p{k}/pre/mask.nii.gz", "split": "train" if k < 2 else "val"} for k in range(3)]
        edit(rows)
        write_sheet(data / "patients.tsv", rows)
        return Setup(_train_argv(e, data), name)
    return build


def _set(index: int, **cells):
    def edit(rows):
        rows[index].update(cells)
    return edit


@case("train-no-sheet", "train", "data folder without patients.tsv", 2, r"patients sheet not found")
def _(e):
    data = e.assets.data_dir(e.p("data"), with_sheet=False)
    return Setup(_train_argv(e, data), "patients.tsv")


CASES += [
    Case("train-image-missing", "train", "a sheet row whose image file does not exist",
         _sheet_case(_set(0, image="p0/pre/gone.nii.gz"), name="gone.nii.gz"), 2, r"not found|does not exist"),
    Case("train-id-dotdot", "train", "patient id '../x'", _sheet_case(_set(0, patient="../x")), 2,
         r"unsafe or empty patient id"),
    Case("train-id-semicolon", "train", "patient id 'a;b'", _sheet_case(_set(0, patient="a;b")), 2,
         r"unsafe or empty patient id"),
    Case("train-id-space", "train", "patient id 'a b'", _sheet_case(_set(0, patient="a b")), 2,
         r"unsafe or empty patient id"),
    Case("train-stage-unknown", "train", "stage 'preop'", _sheet_case(_set(1, stage="preop")), 2,
         r"stage must be one of"),
    Case("train-duplicate-row", "train", "the same patient and stage twice",
         _sheet_case(lambda rows: rows.append(dict(rows[0]))), 2, r"duplicate row"),
    Case("train-no-train-split", "train", "no row in split 'train'",
         _sheet_case(lambda rows: [r.update(split="val") for r in rows]), 2, r"no training cases|split"),
]


@case("train-sheet-no-header", "train", "patients.tsv without the required columns", 2, r"missing column")
def _(e):
    data = e.assets.data_dir(e.p("data"), with_sheet=False)
    (data / "patients.tsv").write_text("p0 pre p0/pre/image.nii.gz\n")
    return Setup(_train_argv(e, data), "patients.tsv")


@case("train-mask-wrong-grid", "train", "a mask on another grid (16^3) than its image", 2, r"does not match")
def _(e):
    import nibabel as nib

    data = e.assets.data_dir(e.p("data"))
    nib.save(nib.Nifti1Image(np.zeros((16, 16, 16), np.uint8) + np.pad(np.ones((4, 4, 4), np.uint8), 6),
                             grid_affine((16, 16, 16), 4.0)), data / "p0" / "pre" / "mask.nii.gz")
    return Setup(_train_argv(e, data), "mask.nii.gz")


@case("train-config-missing", "train", "--config file does not exist", 2, r"cannot read the configuration")
def _(e):
    data = e.assets.data_dir(e.p("data"))
    argv = _train_argv(e, data)
    argv[argv.index("--config") + 1] = str(e.p("gone.yaml"))
    return Setup(argv, "gone.yaml")


@case("train-config-not-yaml", "train", "--config that is not YAML", 2, r"not valid YAML")
def _(e):
    data = e.assets.data_dir(e.p("data"))
    cfg = e.p("broken.yaml")
    cfg.write_text("model: {input_size: 32\n  train: [\n")
    argv = _train_argv(e, data)
    argv[argv.index("--config") + 1] = str(cfg)
    return Setup(argv, "broken.yaml")


@case("train-resume-corrupt", "train", "--resume with RUN/checkpoints/last.pt of random bytes", 2,
      r"corrupt|truncated|not a")
def _(e):
    data = e.assets.data_dir(e.p("data"))
    last = e.p("run") / "checkpoints" / "last.pt"
    last.parent.mkdir(parents=True)
    last.write_bytes(RNG_BYTES)
    return Setup(_train_argv(e, data, "--resume"), "last.pt")


@case("train-resume-wrong-shapes", "train", "--resume with a last.pt of another architecture", 2,
      r"do not fit|shape|mismatch|architecture")
def _(e):
    data = e.assets.data_dir(e.p("data"))
    last = e.p("run") / "checkpoints" / "last.pt"
    last.parent.mkdir(parents=True)
    import torch

    record = torch.load(e.assets.wrong_shape_weights, weights_only=True)
    record.update(format="kidmesh-checkpoint-v1", optimizer={}, best=None, step=1,
                  rng_torch=torch.get_rng_state())
    torch.save(record, last)
    return Setup(_train_argv(e, data, "--resume"), "last.pt")


@case("train-out-uncreatable", "train", "--out below a regular file", 4, r"cannot create|not writable|cannot write")
def _(e):
    data = e.assets.data_dir(e.p("data"))
    blocker = e.p("somefile")
    blocker.write_text("x\n")
    argv = _train_argv(e, data)
    argv[argv.index("--out") + 1] = str(blocker / "run")
    return Setup(argv, "somefile")


# ------------------------------------------------------------------------------ more arguments and formats

def _args_case(argv_of: Callable[[Env], list[str]], name: str):
    def build(e):
        return Setup(argv_of(e), name)
    return build


CASES += [
    Case("preprocess-size-huge", "preprocess", "--size 100000 (a 10^15-voxel crop)",
         _args_case(lambda e: ["preprocess", "-i", str(_image_file(e)), "-o", str(e.p("out")), "--size", "100000"],
                    "100000"), 2, r"crop size"),
    Case("reconstruct-size-small", "reconstruct", "--size 8",
         _args_case(lambda e: _reconstruct_argv(e, _image_file(e))[:-4] + ["--size", "8"], "--size"), 2,
         r"at least 16"),
    Case("evaluate-seed-negative", "evaluate", "--seed -1",
         _args_case(lambda e: _evaluate_argv(e.assets.copy("surface", e.p("t.vtp")), e.p("t.vtp"), "--seed=-1"),
                    "--seed"), 2, r">= 0"),
    Case("solve-flow-not-a-number", "solve", "--flow-rate abc",
         _args_case(lambda e: _solve_argv(e, _mesh_dir(e), "--flow-rate", "abc"), "--flow-rate"), 2,
         r"invalid float"),
    Case("solve-model-unknown", "solve", "--model k-epsilon",
         _args_case(lambda e: _solve_argv(e, _mesh_dir(e), "--model", "k-epsilon"), "--model"), 2,
         r"invalid choice"),
    Case("mesh-export-unknown", "mesh", "--export fbx",
         _args_case(lambda e: ["mesh", "-i", str(e.assets.copy("surface", e.p("s.vtp"))), "-o", str(e.p("md")),
                               "--export", "fbx"], "fbx"), 2, r"unknown export format"),
    Case("mesh-clip-radii", "mesh", "--clip-radii 10",
         _args_case(lambda e: ["mesh", "-i", str(e.assets.copy("surface", e.p("s.vtp"))), "-o", str(e.p("md")),
                               "--clip-radii", "10"], "--clip-radii"), 2, r"within"),
    Case("mesh-single-inlet-two-landmarks", "mesh", "--single-inlet with two --inlet landmarks",
         _args_case(lambda e: ["mesh", "-i", str(e.assets.copy("surface", e.p("s.vtp"))), "-o", str(e.p("md")),
                               "--single-inlet", "--inlet", "1,1,1", "2,2,2"], "--single-inlet"), 2, r"at most one"),
    Case("phantom-snr-zero", "phantom", "--snr 0",
         _args_case(lambda e: _phantom_argv(e.p("cohort"), "--snr", "0"), "SNR"), 2, r"positive"),
    Case("phantom-size-tiny", "phantom", "--size 4",
         _args_case(lambda e: ["phantom", "--out", str(e.p("c")), "--patients", "1", "--seed", "1", "--size", "4"],
                    "size"), 2, r"at least 16"),
    Case("phantom-slice-zero", "phantom", "--slice-mm 0",
         _args_case(lambda e: _phantom_argv(e.p("cohort"), "--slice-mm", "0"), "slice"), 2, r"positive"),
]


@case("solve-meshdir-is-file", "solve", "-m names a regular file", 2, r"not a (mesh )?(directory|folder)")
def _(e):
    f = _image_file(e, "image.nii.gz")
    return Setup(_solve_argv(e, f), "image.nii.gz")


def _surface_text(name: str, text: str):
    def build(e):
        p = e.p(name)
        p.write_text(text)
        return p
    return build


for _suffix, _text in ((".stl", "solid broken\n facet normal 0 0 1\n  outer loop\n   vertex 0 0\n"),
                       (".ply", "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nend_header\n1\n"),
                       (".obj", "v 0 0\nf 1 2 3\n"),
                       (".vtk", "# vtk DataFile Version 3.0\ngarbage\nASCII\nDATASET POLYDATA\nPOINTS 3 float\n1 2\n")):
    _fmt = _suffix[1:]
    CASES.append(Case(f"evaluate-corrupt-{_fmt}", "evaluate", f"a corrupt ASCII {_fmt.upper()} surface",
                      _eval_case(_surface_text(f"broken{_suffix}", _text)), 2, r"cannot read|no points|not a|empty|no surface"))
    CASES.append(Case(f"validate-corrupt-{_fmt}", "validate", f"a corrupt ASCII {_fmt.upper()} surface",
                      _validate_case(_surface_text(f"broken{_suffix}", _text)), 2,
                      r"cannot read|no points|not a|empty|no polygons"))


@case("preprocess-nhdr-data-missing", "preprocess", "detached NRRD header whose data file is missing", 2,
      r"cannot read|not a readable|data")
def _(e):
    p = e.p("scan.nhdr")
    p.write_text("NRRD0004\ntype: float\ndimension: 3\nsizes: 32 32 32\nspacings: 2 2 2\nencoding: raw\n"
                 "endian: little\ndata file: scan.raw\n\n")
    return Setup(_preprocess_argv(e, p), "scan")


@case("preprocess-mha-huge", "preprocess", "MetaImage header declaring 4096^3 voxels", 2, r"more than the limit")
def _(e):
    p = e.p("huge.mha")
    p.write_bytes(b"ObjectType = Image\nNDims = 3\nDimSize = 4096 4096 4096\nElementSpacing = 0.1 0.1 0.1\n"
                  b"ElementType = MET_FLOAT\nElementDataFile = LOCAL\n" + bytes(64))
    return Setup(_preprocess_argv(e, p), "huge.mha")


@case("preprocess-single-slice-3d", "preprocess", "a 3-D header with one slice (32 x 32 x 1)", 2, r"not a 3-D|slice")
def _(e):
    image, _, affine = ellipsoid_volume()
    return Setup(_preprocess_argv(e, write_nifti(e.p("one_slice.nii.gz"), image[:, :, :1].copy(), affine)),
                 "one_slice.nii.gz")


@case("report-surface-missing", "report", "--pre-surface that does not exist", 2, r"does not exist")
def _(e):
    mesh = _mesh_dir(e)
    res = e.assets.copy("results_dir", e.p("results"))
    return Setup(_report_argv(e, res, mesh, "--pre-surface", str(e.p("recon.vtp"))), "recon.vtp")


@case("report-sweeps-not-json", "report", "--sweeps manifest that is not JSON", 2, r"not valid JSON")
def _(e):
    mesh = _mesh_dir(e)
    res = e.assets.copy("results_dir", e.p("results"))
    m = e.p("sweeps.json")
    m.write_text("[{kind: viscosity}]")
    return Setup(_report_argv(e, res, mesh, "--sweeps", str(m)), "sweeps.json")


@case("report-output-uncreatable", "report", "-o below a regular file", 4, r"cannot create|not writable|cannot write",
      slow=True)
def _(e):
    mesh = _mesh_dir(e)
    res = e.assets.copy("results_dir", e.p("results"))
    blocker = e.p("somefile")
    blocker.write_text("x\n")
    argv = _report_argv(e, res, mesh)
    argv[argv.index("-o") + 1] = str(blocker / "report.html")
    return Setup(argv, "somefile")


@case("train-max-steps-negative", "train", "--max-steps -1", 2, r"--max-steps")
def _(e):
    data = e.assets.data_dir(e.p("data"))
    return Setup(_train_argv(e, data, "--max-steps=-1"), "--max-steps")


@case("solve-keeps-previous-results", "solve", "a results folder from an earlier run, then a corrupt mesh: "
      "the old results must stay untouched", 2, r"inverted")
def _(e):
    mesh = _mesh_dir(e)
    e.assets.copy("results_dir", e.p("results"))
    import pyvista as pv

    grid = pv.read(mesh / "mesh-complete.mesh.vtu")
    _invert_some(grid)
    grid.save(mesh / "mesh-complete.mesh.vtu")
    return Setup(_solve_argv(e, mesh), "mesh-complete.mesh.vtu")


@case("preprocess-keeps-previous-output", "preprocess", "an output folder from an earlier run, then a truncated "
      "image: the old crop must stay untouched", 2, r"truncated|corrupt")
def _(e):
    out = e.p("out")
    out.mkdir()
    (out / "input.nii.gz").write_bytes(b"previous crop")
    (out / "transform.json").write_text("{}")
    image = bad_truncated(e)
    return Setup(_preprocess_argv(e, image), image.name)


@case("mesh-keeps-previous-meshdir", "mesh", "a mesh directory from an earlier run, then an open surface: "
      "the old mesh must stay untouched", 1, r"watertight")
def _(e):
    e.assets.copy("mesh_dir", e.p("meshdir"))
    s = surf_open(e)
    return Setup(["mesh", "-i", str(s), "-o", str(e.p("meshdir"))], s.name)


def commands_covered() -> set[str]:
    return {c.command for c in CASES}
