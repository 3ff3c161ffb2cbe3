"""Template meshes: genus-0, kidney-shaped, in the normalised crop frame [-1, 1]^3.

Construction (paper section III-D, made reproducible):
1. the implicit surface of the mean training mask: every cropped training mask (S^3, already
   centred on its own centroid by the preprocessing) is shifted so that its centroid is the crop
   centre, the masks are averaged, smoothed (Gaussian, sigma 1 voxel) and the 0.5 level set is
   extracted by marching cubes (largest component);
2. "isotropic remeshing" onto a fixed spherical topology: a near-uniform triangulation of the
   sphere is cast radially from the centre onto that surface (outermost hit), then relaxed by
   a few Laplacian steps, each re-projected radially. The result is star-shaped around the
   centre, hence free of self-intersections, closed, outward oriented and of genus 0.

Vertex counts: 162 and 642 are icospheres (subdivision 2 and 3), exactly the paper's counts.
56 is not an icosphere count (12, 42, 162, 642, ...): for it we place 56 points on the sphere by
a Fibonacci spiral (near-uniform) and triangulate them by their spherical Delaunay
triangulation (the convex hull of points on a sphere, exact there; 108 faces, oriented
outward). Without training masks, `ellipsoid_template` gives a kidney-sized ellipsoid (tests
and bootstrapping only). The released code's projection onto a sphere is `projection="unit_sphere"`:
the template directions on a sphere of the shape's mean radius.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import ConvexHull
from skimage import measure

from foundation.atomic import atomic_file
from foundation.errors import InputError
from kidmesh import ASSET_DIR

TEMPLATE_SIZES = (56, 162, 642)
# Semi-axes of the fallback ellipsoid in normalised units (x 64 mm for the 128 mm crop: about
# 29 x 19 x 16 mm, a hydronephrotic collecting system).
ELLIPSOID_AXES = (0.45, 0.30, 0.25)


def orient_outward(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Flip every face whose normal points towards the centroid of a star-shaped mesh."""
    centre = vertices.mean(axis=0)
    tri = vertices[faces]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    inward = np.einsum("ij,ij->i", normal, tri.mean(axis=1) - centre) < 0
    faces = faces.copy()
    faces[inward] = faces[inward][:, [0, 2, 1]]
    return faces


def sphere_topology(n_vertices: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit-sphere vertices (n, 3) and outward faces (2n - 4, 3) for n in 56, 162, 642."""
    if n_vertices == 56:
        i = np.arange(n_vertices) + 0.5
        z = 1.0 - 2.0 * i / n_vertices
        theta = np.pi * (1.0 + 5.0 ** 0.5) * i
        r = np.sqrt(1.0 - z ** 2)
        v = np.stack([r * np.cos(theta), r * np.sin(theta), z], axis=1)
        faces = ConvexHull(v).simplices.astype(np.int64)
        return v, orient_outward(v, faces)
    subdivisions = {162: 2, 642: 3}.get(n_vertices)
    if subdivisions is None:
        raise ValueError(f"template size must be one of {TEMPLATE_SIZES}, got {n_vertices}")
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(ico.vertices, dtype=np.float64)
    return v, orient_outward(v, np.asarray(ico.faces, dtype=np.int64))


def ellipsoid_template(n_vertices: int = 162, axes: tuple[float, float, float] = ELLIPSOID_AXES
                       ) -> tuple[np.ndarray, np.ndarray]:
    """A kidney-sized ellipsoid template in normalised coordinates (fallback when no masks)."""
    v, f = sphere_topology(n_vertices)
    return (v * np.asarray(axes)).astype(np.float32), f


def mean_mask(masks: list[np.ndarray]) -> np.ndarray:
    """Average of the masks (each (S, S, S), {0, 1}) after moving each centroid to the centre."""
    if not masks:
        raise InputError("no training masks to build a template from")
    size = masks[0].shape
    centre = (np.asarray(size) - 1) / 2.0
    total = np.zeros(size, dtype=np.float64)
    for mask in masks:
        if mask.shape != size:
            raise InputError(f"training masks differ in shape: {mask.shape} vs {size}")
        m = (np.asarray(mask) > 0).astype(np.float64)
        if m.sum() == 0:
            raise InputError("a training mask is empty")
        shift = centre - np.array(ndimage.center_of_mass(m))
        total += ndimage.shift(m, shift, order=1, mode="constant")
    return total / len(masks)


def _outermost_radius(surface_v: np.ndarray, surface_f: np.ndarray, centre: np.ndarray,
                      directions: np.ndarray) -> np.ndarray:
    """Distance from `centre` along each unit direction (n, 3) to the farthest hit of the mesh."""
    mesh = trimesh.Trimesh(surface_v, surface_f, process=False)
    origins = np.repeat(centre[None], len(directions), axis=0)
    locations, ray_index, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=True)
    radius = np.zeros(len(directions))
    np.maximum.at(radius, ray_index, np.linalg.norm(locations - centre, axis=1))
    if (radius <= 0).any():
        raise InputError("the mean training mask is not star-shaped around its centroid; cannot build a template")
    return radius


def shape_template(implicit: np.ndarray, n_vertices: int, level: float = 0.5, relax_steps: int = 5
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Template with `n_vertices` on the `level` set of `implicit` (S, S, S), in normalised coords."""
    size = implicit.shape[0]
    smooth = ndimage.gaussian_filter(implicit.astype(np.float64), sigma=1.0)
    if not smooth.max() > level:
        raise InputError("the mean training mask has no region above 0.5: the masks do not overlap")
    verts, faces, _, _ = measure.marching_cubes(np.pad(smooth, 1), level=level)
    verts = (verts - 1.0) * 2.0 / (size - 1) - 1.0          # voxel index -> normalised
    faces = faces.astype(np.int64)
    labels = _face_components(faces, len(verts))
    largest = np.bincount(labels).argmax()
    faces = faces[labels == largest]
    centre = np.zeros(3)
    directions, sphere_faces = sphere_topology(n_vertices)
    radius = _outermost_radius(verts, faces, centre, directions)
    points = directions * radius[:, None]
    edges = np.concatenate([sphere_faces[:, [0, 1]], sphere_faces[:, [1, 2]], sphere_faces[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    degree = np.bincount(edges[:, 0], minlength=n_vertices)[:, None]
    for _ in range(relax_steps):
        neighbour = np.zeros_like(points)
        np.add.at(neighbour, edges[:, 0], points[edges[:, 1]])
        moved = 0.5 * points + 0.5 * neighbour / degree
        d = moved / np.linalg.norm(moved, axis=1, keepdims=True)
        points = d * _outermost_radius(verts, faces, centre, d)[:, None]
    return points.astype(np.float32), orient_outward(points, sphere_faces)


def _face_components(faces: np.ndarray, n_vertices: int) -> np.ndarray:
    rows = np.concatenate([faces[:, 0], faces[:, 1]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    graph = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
    _, labels = connected_components(graph, directed=False)
    return labels[faces[:, 0]]


def build_templates(masks: list[np.ndarray], sizes: tuple[int, ...] = TEMPLATE_SIZES
                    ) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Templates of every size from cropped training masks (list of (S, S, S))."""
    implicit = mean_mask(masks)
    return {n: shape_template(implicit, n) for n in sizes}


def to_unit_sphere(vertices: np.ndarray) -> np.ndarray:
    """The released code's sphere projection: template directions at the shape's mean radius."""
    r = np.linalg.norm(vertices, axis=1, keepdims=True)
    return (vertices / r * r.mean()).astype(np.float32)


def save_template(path: str | Path, vertices: np.ndarray, faces: np.ndarray, source: str) -> None:
    with atomic_file(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, vertices=vertices.astype(np.float32), faces=faces.astype(np.int64), source=np.array(source))


def load_template(n_vertices: int = 162, path: str | Path | None = None, projection: str = "shape"
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Template (vertices (n, 3) float32 normalised, faces (2n - 4, 3) int64).

    `path`: an npz written by save_template; default the shipped kidmesh/assets/template_<n>.npz,
    or the ellipsoid fallback when that asset does not exist."""
    path = Path(path) if path is not None else ASSET_DIR / f"template_{n_vertices}.npz"
    if path.is_file():
        try:
            with np.load(path) as data:
                v, f = data["vertices"].astype(np.float32), data["faces"].astype(np.int64)
        except (OSError, KeyError, ValueError) as err:
            raise InputError(f"not a template file (npz with vertices, faces): {err}", path) from err
        if len(v) != n_vertices or f.shape != (2 * n_vertices - 4, 3):
            raise InputError(f"template has {len(v)} vertices / {len(f)} faces, expected {n_vertices} / "
                             f"{2 * n_vertices - 4}", path)
    else:
        v, f = ellipsoid_template(n_vertices)
    if projection == "unit_sphere":
        v = to_unit_sphere(v)
    return v, f
