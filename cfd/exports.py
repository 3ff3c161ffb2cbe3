"""Exports of a tagged mesh for other solvers (meshio).

  gmsh   Gmsh 2.2 ASCII (`mesh.msh`): tetrahedra with physical tag 1 ("fluid"), boundary
         triangles with their ModelFaceID as physical tag and the face names as
         $PhysicalNames, which OpenFOAM's gmshToFoam turns into patches.
  medit  Medit `.mesh` (FreeFEM, MMG): triangle references = ModelFaceID, tetrahedra ref 1.
  xdmf   XDMF 3 with inline XML data (`mesh.xdmf`) of the tetrahedra and a `mesh_facets.xdmf` of the
         boundary triangles with `ModelFaceID` (FEniCS/dolfinx convention of two files).
  svmp   an svMultiPhysics case beside the mesh directory (`solver.xml` and its inflow files,
         `cfd.svmp_export`): the mesh directory itself is already in svMultiPhysics' layout.
Coordinates stay in mm (as in the mesh directory); `faces.json` documents the units.
"""
from __future__ import annotations

import io
from pathlib import Path

import meshio
import numpy as np

from cfd.meshdir import TaggedMesh
from cfd.svmp_export import SvmpCase, write_svmp_case
from foundation.atomic import atomic_file, write_text_atomic
from foundation.errors import InputError

FORMATS = ("gmsh", "medit", "xdmf", "svmp")


def parse_formats(text: str) -> list[str]:
    """'gmsh,medit' -> ['gmsh', 'medit']; InputError for an unknown name."""
    names = [t.strip().lower() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in FORMATS]
    if unknown:
        raise InputError(f"unknown export format(s) {', '.join(unknown)} (choose from {', '.join(FORMATS)})")
    return list(dict.fromkeys(names))


def export_mesh(mesh: TaggedMesh, out_dir: str | Path, formats: list[str], svmp_case: SvmpCase | None = None
                ) -> list[Path]:
    """Write the requested formats into `out_dir` (each file atomically); returns the paths.
    `svmp_case`: the physics of the svmp export (default: `SvmpCase()`, `kidmesh solve`'s defaults)."""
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
            # meshio's XDMF writer needs h5py even for inline XML data; XDMF 3 with inline XML
            # is simple enough to write directly (readable by ParaView and meshio)
            path = out_dir / "mesh.xdmf"
            write_text_atomic(path, _xdmf(mesh.points_mm, tets, "Tetrahedron"))
            facets = out_dir / "mesh_facets.xdmf"
            write_text_atomic(facets, _xdmf(mesh.points_mm, tris, "Triangle", ids))
            written.append(facets)
        elif fmt == "svmp":
            written.extend(write_svmp_case(mesh, out_dir, svmp_case))
            continue
        else:
            raise InputError(f"unknown export format {fmt!r}")
        written.append(path)
    return written


def _table(values: np.ndarray, fmt: str) -> str:
    buf = io.StringIO()
    np.savetxt(buf, values, fmt=fmt)
    return buf.getvalue()


def _xdmf(points: np.ndarray, cells: np.ndarray, topology: str, face_ids: np.ndarray | None = None) -> str:
    n, k = cells.shape
    attribute = ""
    if face_ids is not None:
        attribute = (f'      <Attribute Name="ModelFaceID" AttributeType="Scalar" Center="Cell">\n'
                     f'        <DataItem Dimensions="{n}" NumberType="Int" Format="XML">\n'
                     f'{_table(face_ids.reshape(-1, 1), "%d")}        </DataItem>\n      </Attribute>\n')
    return (f'<?xml version="1.0"?>\n<Xdmf Version="3.0">\n  <Domain>\n'
            f'    <Grid Name="mesh" GridType="Uniform">\n'
            f'      <Topology TopologyType="{topology}" NumberOfElements="{n}">\n'
            f'        <DataItem Dimensions="{n} {k}" NumberType="Int" Format="XML">\n'
            f'{_table(cells, "%d")}        </DataItem>\n      </Topology>\n'
            f'      <Geometry GeometryType="XYZ">\n'
            f'        <DataItem Dimensions="{len(points)} 3" NumberType="Float" Precision="8" Format="XML">\n'
            f'{_table(points, "%.17g")}        </DataItem>\n      </Geometry>\n'
            f'{attribute}    </Grid>\n  </Domain>\n</Xdmf>\n')
