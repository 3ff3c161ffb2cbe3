"""Valid, tiny inputs for every stage, from which the bad-input builders derive their bad files.

Everything is small enough that a stage runs on it in about a second: a 32^3 MRU-like volume at
2 mm (bright ellipsoidal collecting system on darker tissue, Gaussian noise) with its 0/1 mask; an
icosphere surface (mm) inside it; a structured tetrahedral box duct (3 x 3 x 6 cubes, 2 x 2 x 4 mm,
inlet cap at z = 0, outlet cap at z = 4 mm) as a mesh directory; its results folder (one Stokes
solve); a training sheet of three such volumes; a tiny network configuration. `Assets` builds each
one lazily, once, below one folder; builders copy what they corrupt.
"""
from __future__ import annotations

import functools
import gzip
import itertools
import json
import shutil
from pathlib import Path

import nibabel as nib
import numpy as np
import trimesh
import yaml

from cfd.meshdir import FaceInfo, TaggedMesh, boundary_faces_of_tets, write_mesh_dir
from cfd.solve import solve_mesh_dir
from foundation.geometry import orient_tets_positive
from kidmesh.surface_io import write_surface

SHAPE = (32, 32, 32)
VOXEL_MM = 2.0
CENTRE_MM = (2.0, 1.0, -1.0)
AXES_MM = (16.0, 11.0, 9.0)
TINY_MODEL = {"input_size": 32, "voxel_mm": 2.0, "channels": [4, 8, 16, 32, 64], "stage_levels": [[1], [3]],
              "vu_steps": 1, "template_vertices": 162}
TINY_TRAIN = {"steps": 1, "checkpoint_every": 1, "validate_every": 1, "log_every": 1, "threads": 1, "seed": 3}


def grid_affine(shape=SHAPE, voxel=VOXEL_MM) -> np.ndarray:
    """(4, 4) voxel -> world RAS mm, centred on the origin."""
    affine = np.diag([voxel, voxel, voxel, 1.0])
    affine[:3, 3] = -np.asarray(shape, dtype=float) * voxel / 2
    return affine


def ellipsoid_volume(shape=SHAPE, voxel=VOXEL_MM, centre=CENTRE_MM, axes=AXES_MM, seed=0
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image float32, mask uint8, affine): urine 1000, tissue 100, noise sd 30 (a T2-like contrast)."""
    affine = grid_affine(shape, voxel)
    idx = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1)
    world = idx * voxel + affine[:3, 3]
    r = (((world - np.asarray(centre)) / np.asarray(axes)) ** 2).sum(-1)
    mask = (r <= 1).astype(np.uint8)
    rng = np.random.default_rng(seed)
    image = (100.0 + 900.0 * mask + 30.0 * rng.standard_normal(shape)).astype(np.float32)
    return image, mask, affine


def write_nifti(path: Path, data: np.ndarray, affine: np.ndarray, *, shape: tuple[int, ...] | None = None,
                pixdim: tuple[float, ...] | None = None, sform_code: int = 1, qform_code: int = 1,
                payload: bytes | None = None) -> Path:
    """Write a NIfTI-1 file byte by byte (gzip if the name ends in .gz), so that the header can
    say things nibabel would not write: a zero/NaN pixdim, a shape the data does not have, a
    singular sform. `payload` replaces the voxel bytes (None: `data` in Fortran order)."""
    data = np.asarray(data)
    header = nib.Nifti1Header()
    header.set_data_dtype(data.dtype)
    header.set_data_shape(shape if shape is not None else data.shape)
    header.set_sform(affine, code=sform_code)
    if qform_code:
        header.set_qform(affine, code=qform_code)
    else:
        header["qform_code"] = 0
    if pixdim is not None:
        header["pixdim"][1:1 + len(pixdim)] = pixdim
    header["vox_offset"] = 352
    header.set_xyzt_units(xyz="mm")
    blob = header.binaryblock + b"\0" * 4 + (data.tobytes(order="F") if payload is None else payload)
    path = Path(path)
    if path.name.endswith(".gz"):
        with gzip.open(path, "wb") as fh:
            fh.write(blob)
    else:
        path.write_bytes(blob)
    return path


def icosphere(radius_mm: float = 8.0, centre=CENTRE_MM, subdivisions: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Closed, outward icosphere: vertices (V, 3) mm, faces (F, 3) int64."""
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius_mm)
    return np.asarray(m.vertices, dtype=np.float64) + np.asarray(centre), np.asarray(m.faces, dtype=np.int64)


def box_mesh(cells=(3, 3, 6), size_mm=(2.0, 2.0, 4.0)):
    """A tagged structured tetrahedral duct (cfd.meshdir.TaggedMesh): each cube split into six
    tetrahedra (Kuhn), inlet cap z = 0 (id 2), outlet cap z = L (id 3), the rest wall (id 1)."""
    n = np.asarray(cells)
    axes = [np.linspace(0.0, s, c + 1) for s, c in zip(size_mm, cells)]
    points = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
    strides = np.array([(n[1] + 1) * (n[2] + 1), n[2] + 1, 1])
    base = np.stack(np.meshgrid(*[np.arange(c) for c in cells], indexing="ij"), axis=-1).reshape(-1, 3)
    tets = []
    for perm in itertools.permutations(range(3)):
        corner = np.zeros(3, dtype=int)
        path = [corner.copy()]
        for axis in perm:
            corner[axis] += 1
            path.append(corner.copy())
        tets.append(np.stack([(base + p) @ strides for p in path], axis=1))
    tets = np.concatenate(tets).astype(np.int64)
    tets, _ = orient_tets_positive(points, tets)
    faces, owners = boundary_faces_of_tets(tets)
    corners = points[faces]
    cross = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    nz = cross[:, 2] / np.linalg.norm(cross, axis=1)
    ids = np.ones(len(faces), dtype=np.int64)
    ids[nz < -0.99] = 2
    ids[nz > 0.99] = 3
    infos = []
    for name, fid, role in (("wall", 1, "wall"), ("inlet", 2, "inlet"), ("outlet", 3, "outlet")):
        sel = ids == fid
        areas = 0.5 * np.linalg.norm(cross[sel], axis=1)
        area = float(areas.sum())
        centroid = (corners[sel].mean(axis=1) * areas[:, None]).sum(axis=0) / area
        normal = [0.0, 0.0, 0.0] if role == "wall" else [0.0, 0.0, -1.0 if role == "inlet" else 1.0]
        infos.append(FaceInfo(name, fid, role, area, centroid.tolist(), normal,
                              0.0 if role == "wall" else float(np.sqrt(area / np.pi))))
    return TaggedMesh(points, tets, faces, ids, owners, infos, {"generator": "tests/reliability/fixtures.py"})


class Assets:
    """Valid inputs, each built on first use below `root` (share one per test session)."""

    def __init__(self, root: Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)

    @functools.cached_property
    def image(self) -> Path:
        image, _, affine = ellipsoid_volume()
        path = self.root / "image.nii.gz"
        nib.save(nib.Nifti1Image(image, affine), path)
        return path

    @functools.cached_property
    def surface(self) -> Path:
        path = self.root / "truth.vtp"
        write_surface(path, *icosphere(subdivisions=3))
        return path

    @functools.cached_property
    def mesh_dir(self) -> Path:
        return write_mesh_dir(box_mesh(), self.root / "mesh")

    @functools.cached_property
    def results_dir(self) -> Path:
        solve_mesh_dir(self.mesh_dir, self.root / "results", flow_rate_ml_min=1.0, write_p2=False)
        return self.root / "results"

    @functools.cached_property
    def config(self) -> Path:
        path = self.root / "tiny.yaml"
        path.write_text(yaml.safe_dump({"model": TINY_MODEL, "train": TINY_TRAIN}), encoding="utf-8")
        return path

    @functools.cached_property
    def wrong_shape_weights(self) -> Path:
        """A KidMesh weights record (format, config, model) whose tensors have other shapes than
        the network its config describes (a checkpoint of another architecture)."""
        # torch and the network are heavy (seconds): only the cases that load weights pay for them
        import torch

        from kidmesh.model.config import config_from_dict
        from kidmesh.model.kidmesh_net import build_model
        from kidmesh.templates import ellipsoid_template
        from kidmesh.checkpoint import weights_record

        config = config_from_dict({"model": TINY_MODEL, "train": TINY_TRAIN})
        model = build_model(config.model, ellipsoid_template(162, (0.3, 0.3, 0.3)))
        record = weights_record(model, config, 1, {"dice": 0.5})
        # Grow every weight matrix / kernel by one along each axis; buffers (template) stay valid.
        record["model"] = {k: (torch.zeros(tuple(s + 1 for s in v.shape)) if v.is_floating_point() and v.ndim >= 2
                               else v) for k, v in record["model"].items()}
        path = self.root / "wrong_shape.pt"
        torch.save(record, path)
        return path

    def data_dir(self, dest: Path, rows: list[dict[str, str]] | None = None, with_sheet: bool = True) -> Path:
        """A training folder at `dest` with three cases p0..p2 (two train, one val) and
        patients.tsv; `rows` replaces the sheet's rows (dicts of column -> cell)."""
        dest.mkdir(parents=True, exist_ok=True)
        default = []
        for k in range(3):
            centre = (2.0 * k - 2, 1.0, -1.0)
            image, mask, affine = ellipsoid_volume(centre=centre, axes=(16 + 2 * k, 11 + k, 9), seed=k)
            folder = dest / f"p{k}" / "pre"
            folder.mkdir(parents=True, exist_ok=True)
            nib.save(nib.Nifti1Image(image, affine), folder / "image.nii.gz")
            nib.save(nib.Nifti1Image(mask, affine), folder / "mask.nii.gz")
            default.append({"patient": f"p{k}", "stage": "pre", "image": f"p{k}/pre/image.nii.gz",
                            "mask": f"p{k}/pre/mask.nii.gz", "split": "train" if k < 2 else "val",
                            "center": ",".join(f"{c:g}" for c in centre)})
        if with_sheet:
            write_sheet(dest / "patients.tsv", default if rows is None else rows)
        return dest

    def copy(self, name: str, dest: Path) -> Path:
        """Copy the asset `name` (a file or folder attribute) to `dest`; returns `dest`."""
        src = getattr(self, name)
        if src.is_dir():
            shutil.copytree(src, dest)
        else:
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dest)
        return dest


def write_sheet(path: Path, rows: list[dict[str, str]]) -> Path:
    columns = list(dict.fromkeys(k for row in rows for k in row))
    lines = ["\t".join(columns)] + ["\t".join(row.get(c, "") for c in columns) for row in rows]
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def write_json(path: Path, record) -> Path:
    path.write_text(json.dumps(record, indent=2), encoding="utf-8")
    return path
