"""Straight-tube mesh directories for flow tests (reusable by any test).

A capped cylinder of radius R and length L along +z (inlet cap at z = 0, outlet cap at z = L) is
tetrahedralised with pytetwild and its boundary triangles are tagged geometrically: a triangle
near z = 0 (z = L) whose normal points along -z (+z) is the inlet (outlet), every other one is
the wall. Coordinates in mm, as in every mesh directory.

    from tests.cfd.tube import tube_mesh, write_tube_mesh_dir
    mesh = tube_mesh()                       # R = 1 mm, L = 6 mm, edge 0.4 mm
    write_tube_mesh_dir(tmp_path / "tube", length_mm=10.0)

pytetwild is slow, so meshes are cached per process and on disk under
.pytest_cache/kidmesh-tubes (git-ignored; KIDMESH_TUBE_CACHE=0 turns that off); `tube_mesh`
returns a fresh copy each call, safe to modify.
"""
from __future__ import annotations

import copy
import functools
import hashlib
import importlib.metadata
import os
from pathlib import Path

import numpy as np
import pytetwild
import trimesh

from cfd.lumen import Tube
from cfd.meshdir import FaceInfo, TaggedMesh, boundary_faces_of_tets, write_mesh_dir
from cfd.volume_mesh import private_working_directory
from foundation.geometry import orient_tets_positive

WALL_ID, INLET_ID, OUTLET_ID = 1, 2, 3
_CACHE_VERSION = 1


def face_info(name: str, face_id: int, role: str, points: np.ndarray, tris: np.ndarray) -> FaceInfo:
    corners = points[tris]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    areas = 0.5 * np.linalg.norm(cross, axis=1)
    area = float(areas.sum())
    centroid = (corners.mean(axis=1) * areas[:, None]).sum(axis=0) / area
    if role == "wall":
        normal, radius = np.zeros(3), 0.0
    else:
        normal = cross.sum(axis=0)
        normal = normal / np.linalg.norm(normal)
        radius = float(np.sqrt(area / np.pi))
    return FaceInfo(name, face_id, role, area, centroid.tolist(), normal.tolist(), radius)


def _cache_file(key: tuple) -> Path | None:
    """An .npz beside the pytest cache, so that repeated test runs skip pytetwild;
    KIDMESH_TUBE_CACHE=0 disables it. The key includes the pytetwild version."""
    if os.environ.get("KIDMESH_TUBE_CACHE", "1") == "0":
        return None
    text = repr((_CACHE_VERSION, importlib.metadata.version("pytetwild")) + key)
    folder = Path(__file__).resolve().parents[2] / ".pytest_cache" / "kidmesh-tubes"
    return folder / (hashlib.sha256(text.encode()).hexdigest()[:20] + ".npz")


def _tetrahedralize(radius_mm: float, length_mm: float, edge_mm: float, sections: int,
                    epsilon: float) -> tuple[np.ndarray, np.ndarray]:
    cache = _cache_file((radius_mm, length_mm, edge_mm, sections, epsilon))
    if cache is not None and cache.is_file():
        with np.load(cache) as data:
            return data["points"], data["tets"]
    surface = trimesh.creation.cylinder(radius=radius_mm, height=length_mm, sections=sections)
    surface.apply_translation([0.0, 0.0, length_mm / 2.0])
    with private_working_directory():      # fTetWild's scratch file stays out of the checkout
        points, tets = pytetwild.tetrahedralize(surface.vertices, surface.faces.astype(np.int32),
                                                edge_length_abs=edge_mm, epsilon=epsilon, num_threads=1)
    points = np.asarray(points, dtype=np.float64)
    tets = np.asarray(tets, dtype=np.int64)
    if cache is not None:
        try:
            cache.parent.mkdir(parents=True, exist_ok=True)
            tmp = cache.with_name(f"{cache.stem}.{os.getpid()}.tmp.npz")
            np.savez(tmp, points=points, tets=tets)
            os.replace(tmp, cache)
        except OSError:
            pass  # a read-only checkout just goes without the cache
    return points, tets


@functools.lru_cache(maxsize=8)
def _tube(radius_mm: float, length_mm: float, edge_mm: float, sections: int,
          epsilon: float) -> TaggedMesh:
    points, tets = _tetrahedralize(radius_mm, length_mm, edge_mm, sections, epsilon)
    points, tets = points.copy(), tets.copy()
    tets, _ = orient_tets_positive(points, tets)
    faces, owners = boundary_faces_of_tets(tets)
    # fTetWild moves some rim vertices off the cap plane (within its envelope), so tag by the
    # triangle normal rather than by exact z: caps face -z / +z, the wall faces sideways.
    corners = points[faces]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    nz = normals[:, 2] / np.linalg.norm(normals, axis=1)
    zc = corners[:, :, 2].mean(axis=1)
    ids = np.full(len(faces), WALL_ID, dtype=np.int64)
    ids[(nz < -0.9) & (zc < 0.5 * length_mm)] = INLET_ID
    ids[(nz > 0.9) & (zc > 0.5 * length_mm)] = OUTLET_ID
    infos = [face_info("wall", WALL_ID, "wall", points, faces[ids == WALL_ID]),
             face_info("inlet", INLET_ID, "inlet", points, faces[ids == INLET_ID]),
             face_info("outlet", OUTLET_ID, "outlet", points, faces[ids == OUTLET_ID])]
    provenance = {"generator": "tests/cfd/tube.py", "radius_mm": radius_mm, "length_mm": length_mm,
                  "edge_mm": edge_mm, "sections": sections, "epsilon": epsilon}
    return TaggedMesh(points, tets, faces, ids, owners, infos, provenance)


def tube_mesh(radius_mm: float = 1.0, length_mm: float = 6.0, edge_mm: float = 0.4,
              sections: int = 64, epsilon: float = 1e-3) -> TaggedMesh:
    """A tagged tetrahedral tube (mm); the defaults are what the project's flow tests share.
    `epsilon` is pytetwild's envelope relative to the bounding-box diagonal."""
    return copy.deepcopy(_tube(float(radius_mm), float(length_mm), float(edge_mm), int(sections),
                               float(epsilon)))


def write_tube_mesh_dir(path: str | Path, **kwargs) -> Path:
    """Write `tube_mesh(**kwargs)` as a mesh directory at `path`; returns the path."""
    return write_mesh_dir(tube_mesh(**kwargs), path)


def effective_radius_mm(mesh: TaggedMesh, role: str = "inlet") -> float:
    """sqrt(A / pi) of the first face with `role`, from its actual triangles (mm): the radius of
    the circle with the faceted cap's area."""
    info = mesh.faces_with_role(role)[0]
    return face_info(info.name, info.id, role, mesh.points_mm, mesh.triangles_of(info.id)).radius_mm


def two_end_kidney_tubes():
    """`cfd.lumen.Tube`s of a coarse two-end collecting system: pelvis r 5 mm at the origin,
    ureter r 2.5 mm 17 mm along -z, calyx r 3 mm along +x to x = 14 mm. The tubes are wide, so
    that a 0.9 mm mesh (cap rims of ~17 edges) passes the 2 % cap-area check, and the ureter is
    the longer tube, so that the anatomy rule finds it."""
    return [Tube((0, 0, 0), (0, 0, 0), 5, 5), Tube((0, 0, -3), (0, 0, -20), 2.5, 2.5),
            Tube((3, 0, 0), (14, 0, 0), 3.0, 3.0)]
