"""Exports of a tagged mesh for other solvers (meshio).

  gmsh   Gmsh 2.2 ASCII (`mesh.msh`): tetrahedra with physical tag 1 ("fluid"), boundary
         triangles with their ModelFaceID as physical tag and the face names as
         $PhysicalNames, which OpenFOAM's gmshToFoam turns into patches.
  medit  Medit `.mesh` (FreeFEM, MMG): triangle references = ModelFaceID, tetrahedra ref 1.
  xdmf   XDMF + HDF5-free XML (`mesh.xdmf`) of the tetrahedra and a `mesh_facets.xdmf` of the
         boundary triangles with `ModelFaceID` (FEniCS/dolfinx convention of two files).
Coordinates stay in mm (as in the mesh directory); `faces.json` documents the units.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from cfd.meshdir import TaggedMesh
from kmcommon.atomic import atomic_file
from kmcommon.errors import InputError

FORMATS = ("gmsh", "medit", "xdmf")


def parse_formats(text: str) -> list[str]:
    """'gmsh,medit' -> ['gmsh', 'medit']; InputError for an unknown name."""
    names = [t.strip().lower() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in FORMATS]
    if unknown:
        raise InputError(f"unknown export format(s) {', '.join(unknown)} (choose from {', '.join(FORMATS)})")
    return list(dict.fromkeys(names))


def export_mesh(mesh: TaggedMesh, out_dir: str | Path, formats: list[str]) -> list[Path]:
    """Write the requested formats into `out_dir` (each file atomically); returns the paths."""
    import meshio

    out_dir = Path(out_dir)
    written = []
    tets = mesh.tets.astype(np.int64)
    tris = mesh.boundary_faces.astype(np.int64)
    ids = mesh.boundary_face_ids.astype(np.int32)
    for fmt in formats:
        if fmt == "gmsh":
            field_data = {"fluid": np.array([1, 3])}
            for face in mesh.faces:
                field_data[face.name] = np.array([face.id, 2])
            m = meshio.Mesh(mesh.points_mm, [("triangle", tris), ("tetra", tets)],
                            cell_data={"gmsh:physical": [ids, np.ones(len(tets), dtype=np.int32)],
                                       "gmsh:geometrical": [ids, np.ones(len(tets), dtype=np.int32)]},
                            field_data=field_data)
            path = out_dir / "mesh.msh"
            with atomic_file(path) as tmp:
                meshio.write(tmp, m, file_format="gmsh22", binary=False)
        elif fmt == "medit":
            m = meshio.Mesh(mesh.points_mm, [("triangle", tris), ("tetra", tets)],
                            cell_data={"medit:ref": [ids, np.ones(len(tets), dtype=np.int32)]})
            path = out_dir / "mesh.mesh"
            with atomic_file(path) as tmp:
                meshio.write(tmp, m, file_format="medit")
        elif fmt == "xdmf":
            path = out_dir / "mesh.xdmf"
            vol = meshio.Mesh(mesh.points_mm, [("tetra", tets)])
            fac = meshio.Mesh(mesh.points_mm, [("triangle", tris)], cell_data={"ModelFaceID": [ids]})
            with atomic_file(path) as tmp:
                meshio.xdmf.write(tmp, vol, data_format="XML")
            facets = out_dir / "mesh_facets.xdmf"
            with atomic_file(facets) as tmp:
                meshio.xdmf.write(tmp, fac, data_format="XML")
            written.append(facets)
        else:
            raise InputError(f"unknown export format {fmt!r}")
        written.append(path)
    return written
