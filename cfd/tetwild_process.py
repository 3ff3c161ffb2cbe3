"""fTetWild (pytetwild) made reproducible: each run in a fresh process, its one random seed pinned.

Why (benchmarks/results_determinism.md): fTetWild inserts the input triangles in an order
shuffled by an `std::mt19937` seeded from `std::random_device` (TriangleInsertion.cpp,
`sort_input_faces`), so every run gives another mesh, even on one thread; pytetwild exposes no
seed. Its other random numbers are fixed per process but carry over from one call to the next:
a function-static `std::mt19937(42)` (`Random::next`, used by the surface simplification) and
the C library's `rand()`. Hence:

* every call runs in a new Python process (`python -m cfd.tetwild_process IN OUT`), where those
  start from the same state whatever ran before;
* that process points the extension's import of `std::random_device::_M_getval` (its GOT
  slot, found in the ELF relocation tables) at a function returning seed, seed + 1, ..., so the
  shuffle is a function of the seed.

Only ELF platforms (Linux) can be pinned; elsewhere `pinned_slots` is 0 and the mesh is a new
draw on every run, as before. Arrays cross the process boundary as .npz files in a private
scratch folder, which is also fTetWild's working directory (it writes __tracked_surface.stl).
"""
from __future__ import annotations

import ctypes
import json
import mmap
import os
import signal
import struct
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import pytetwild
from pytetwild import PyfTetWildWrapper

from foundation.errors import ComputationError

RANDOM_DEVICE_SYMBOL = "_ZNSt13random_device9_M_getvalEv"   # unsigned std::random_device::_M_getval()
SHT_RELA = 4
PROT_READ, PROT_WRITE = 1, 2
PR_SET_PDEATHSIG = 1
# the parent's pid, for the child's check that it did not die before PR_SET_PDEATHSIG was set
PARENT_ENV = "KIDMESH_TETWILD_PARENT"
# the child's arrays and options (file names inside the scratch folder)
INPUT_FILE, OUTPUT_FILE = "tetwild_input.npz", "tetwild_output.npz"
ARRAYS = ("vertices", "faces", "bg_vertices", "bg_tets", "bg_values")


def relocation_offsets(path: str | Path, symbol: str) -> list[int]:
    """Link-time addresses of the GOT slots through which the ELF64 little-endian shared object
    at `path` calls `symbol` (its RELA relocations naming it); [] for any other file."""
    with open(path, "rb") as handle, mmap.mmap(handle.fileno(), 0, access=mmap.ACCESS_READ) as data:
        if data[:4] != b"\x7fELF" or data[4] != 2 or data[5] != 1:
            return []
        shoff, = struct.unpack_from("<Q", data, 0x28)
        shentsize, shnum = struct.unpack_from("<HH", data, 0x3A)
        # (sh_type, sh_offset, sh_size, sh_link) of every section header
        sections = [struct.unpack_from("<4xI16xQQI", data, shoff + i * shentsize) for i in range(shnum)]
        wanted = symbol.encode()
        found = []
        for kind, offset, size, link in sections:
            if kind != SHT_RELA or link >= shnum:
                continue
            symtab_offset, strtab = sections[link][1], sections[sections[link][3]][1]
            for k in range(size // 24):
                r_offset, r_info = struct.unpack_from("<QQ", data, offset + 24 * k)
                if r_info >> 32 == 0:
                    continue
                name_at = strtab + struct.unpack_from("<I", data, symtab_offset + 24 * (r_info >> 32))[0]
                if data[name_at:name_at + len(wanted) + 1] == wanted + b"\0":
                    found.append(int(r_offset))
        return found


def _mappings(path: str | Path) -> list[tuple[int, int, str, int]]:
    """(start, end, permissions, file offset) of each mapping of `path` in this process."""
    real = os.path.realpath(path)
    out = []
    with open("/proc/self/maps", encoding="utf-8") as maps:
        for line in maps:
            parts = line.split(maxsplit=5)
            if len(parts) == 6 and os.path.realpath(parts[5].strip()) == real:
                start, end = (int(x, 16) for x in parts[0].split("-"))
                out.append((start, end, parts[1], int(parts[2], 16)))
    return out


def _write_pointer(address: int, value: int, mappings: list[tuple[int, int, str, int]]) -> None:
    """Store the pointer `value` at `address`, lifting a read-only (RELRO) page for the write."""
    perms = next((p for start, end, p, _ in mappings if start <= address < end), None)
    if perms is None:
        raise OSError(f"address {address:#x} is not in the library's mappings")
    if "w" in perms:
        ctypes.c_void_p.from_address(address).value = value
        return
    libc = ctypes.CDLL(None, use_errno=True)
    page = address & ~(mmap.PAGESIZE - 1)
    if libc.mprotect(ctypes.c_void_p(page), ctypes.c_size_t(mmap.PAGESIZE), PROT_READ | PROT_WRITE):
        raise OSError(ctypes.get_errno(), "mprotect failed")
    ctypes.c_void_p.from_address(address).value = value
    libc.mprotect(ctypes.c_void_p(page), ctypes.c_size_t(mmap.PAGESIZE), PROT_READ)


_GETVAL = ctypes.CFUNCTYPE(ctypes.c_uint, ctypes.c_void_p)
_next_value = [0]


@_GETVAL
def _seeded_getval(_device: int) -> int:
    """What the pinned `std::random_device` returns: seed, seed + 1, ... (mod 2^32)."""
    value = _next_value[0]
    _next_value[0] = (value + 1) & 0xFFFFFFFF
    return value


def pin_random_device(seed: int) -> int:
    """Make pytetwild's `std::random_device` return seed, seed + 1, ... in this process.
    Returns how many call slots were redirected (0: not possible here, e.g. not ELF)."""
    library = PyfTetWildWrapper.__file__
    if not sys.platform.startswith("linux"):
        return 0
    slots = relocation_offsets(library, RANDOM_DEVICE_SYMBOL)
    mappings = _mappings(library)
    base = next((start for start, _, _, offset in mappings if offset == 0), None)
    if not slots or base is None:
        return 0
    _next_value[0] = int(seed) & 0xFFFFFFFF
    target = ctypes.cast(_seeded_getval, ctypes.c_void_p).value
    for slot in slots:    # a shared object's first segment is linked at 0: base is its load bias
        _write_pointer(base + slot, target, mappings)
    return len(slots)


def run_tetwild(vertices: np.ndarray, faces: np.ndarray, options: dict[str, Any],
                bg: tuple[np.ndarray, np.ndarray, np.ndarray], seed: int
                ) -> tuple[np.ndarray, np.ndarray, int]:
    """`pytetwild.tetrahedralize(vertices (n, 3) mm, faces (m, 3), **options)` with the sizing
    field `bg` = (points (p, 3) mm, tets (q, 4), target edge (p,) mm), in a fresh process with
    its random seed pinned to `seed`. Returns (points (N, 3) mm, tets (M, 4), pinned slots).
    Raises ComputationError when fTetWild fails or its process dies."""
    # private scratch, also fTetWild's working directory: two jobs in one folder cannot collide
    with tempfile.TemporaryDirectory(prefix="kidmesh-tetwild-") as scratch:
        arrays = dict(zip(ARRAYS, (np.asarray(vertices, np.float64), np.asarray(faces, np.int32),
                                   np.asarray(bg[0], np.float64), np.asarray(bg[1], np.int32),
                                   np.asarray(bg[2], np.float64))))
        np.savez(Path(scratch) / INPUT_FILE, **arrays,
                 options=np.array(json.dumps({**options, "seed": int(seed)})))
        root = str(Path(__file__).resolve().parents[1])
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])),
               PARENT_ENV: str(os.getpid())}
        done = subprocess.run([sys.executable, "-m", "cfd.tetwild_process", INPUT_FILE, OUTPUT_FILE],
                              cwd=scratch, env=env, capture_output=True, text=True, check=False)
        if done.returncode != 0:
            tail = " ".join((done.stderr or done.stdout).strip().splitlines()[-3:])
            how = f"died of signal {-done.returncode}" if done.returncode < 0 else "failed"
            raise ComputationError(f"fTetWild {how}: {tail or 'no message'}")
        with np.load(Path(scratch) / OUTPUT_FILE) as out:
            return out["points"], out["tets"], int(out["pinned_slots"])


def die_with_parent(parent: int) -> None:
    """Have the kernel kill this process when its parent (pid `parent`) dies (Linux
    PR_SET_PDEATHSIG), so that a killed `kidmesh mesh` or Snakemake job leaves no fTetWild
    running on; exit now if the parent is already gone. Elsewhere, nothing."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:     # it died before the call above
        os._exit(1)


def main(argv: list[str]) -> int:
    """The child: read INPUT (.npz), pin the seed, tetrahedralize, write OUTPUT (.npz)."""
    source, target = argv
    die_with_parent(int(os.environ.get(PARENT_ENV, os.getppid())))
    with np.load(source) as data:
        arrays = {name: data[name] for name in ARRAYS}
        options = json.loads(str(data["options"]))
    pinned = pin_random_device(options.pop("seed"))
    try:
        points, tets = pytetwild.tetrahedralize(
            arrays["vertices"], arrays["faces"], bg_vertices=arrays["bg_vertices"],
            bg_tets=arrays["bg_tets"], bg_values=arrays["bg_values"], **options)
    except (RuntimeError, ValueError) as err:
        print(f"pytetwild: {err}", file=sys.stderr)
        return 1
    np.savez(target, points=np.asarray(points, np.float64), tets=np.asarray(tets, np.int64),
             pinned_slots=np.array(pinned))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
