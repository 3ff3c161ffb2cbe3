"""The ensemble: K plausible surfaces from one, each checked simulation-ready.

Sample i, draw t is the surface moved along its vertex normals by the plane-wave field of
`np.random.default_rng((seed, i, t))` (`cfd.uncertainty.field`), scaled so that its area-weighted
RMS over the surface is `sigma_mm`, then limited to a fraction of the lumen's local radius
(`field.limited_offsets`), along normals averaged over half that radius; the few faces where the
offset still pinches a crease are relaxed (`BaseSurface.relaxed`; a draw that needs it on more than
MAX_RELAXED_FRACTION of the vertices is redrawn). The realised normal
displacement and its RMS are recorded (slightly below sigma where tubes are thin). A draw that is not simulation-ready (closed,
manifold, outward, one genus-0 component, no self-intersection, no sharp fold:
`foundation.surface_validity.check_surface`) is replaced by the next draw t + 1, at most
`max_draws` in all; then ComputationError. A sample depends only on (seed, i), not on K.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from cfd.end_detection import extract_centerline
from cfd.uncertainty.field import (
    NORMAL_RADIUS_MM,
    limited_offsets,
    lumen_radii,
    random_field,
    sharp_fold_vertices,
    smoothed_normals,
    vertex_areas,
    weighted_rms,
)
from foundation.errors import ComputationError
from foundation.geometry import checked_surface_arrays
from foundation.self_intersection import self_intersecting_pairs
from foundation.surface_validity import SurfaceReport, check_surface

MAX_DRAWS = 5
RELAX_ROUNDS = 8
MAX_RELAXED_FRACTION = 0.05   # a draw that needs more relaxation than this is not a smooth offset: redrawn


@dataclass(frozen=True)
class Sample:
    """One checked sample: vertices (V, 3) mm (the faces are the base surface's), the normal
    displacement (V,) mm of every vertex, the draw that passed (0 = first) and its statistics."""

    index: int
    vertices: np.ndarray
    displacement_mm: np.ndarray
    draw: int
    rms_mm: float
    max_abs_mm: float
    relaxed_vertices: int = 0
    rejected: tuple[str, ...] = ()

    def record(self) -> dict:
        """JSON-ready summary (no arrays)."""
        return {"index": self.index, "draw": self.draw, "rms_displacement_mm": self.rms_mm,
                "max_abs_displacement_mm": self.max_abs_mm, "relaxed_vertices": self.relaxed_vertices,
                "rejected_draws": list(self.rejected)}


@dataclass(frozen=True)
class BaseSurface:
    """The surface the samples are drawn from, with what every draw needs: vertices (V, 3) mm,
    faces (F, 3), unit outward vertex normals (V, 3; `field.smoothed_normals`), vertex areas (V,)
    mm^2, the local lumen radii (V,) mm that limit the inward offsets, and the vertex adjacency
    (V, V) of the relaxation."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    radius_mm: np.ndarray
    adjacency: sparse.csr_matrix

    @classmethod
    def of(cls, vertices: np.ndarray, faces: np.ndarray) -> BaseSurface:
        """The surface with its normals, areas and lumen radii (its centerline,
        `cfd.end_detection.extract_centerline`: ComputationError where it has none)."""
        v, f = checked_surface_arrays(vertices, faces)
        centerline = extract_centerline(v, f)
        axis = np.vstack([e.points for e in centerline.ends] + [centerline.pelvis_centre[None]])
        radius = lumen_radii(v, axis)
        edges = np.vstack([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
        adjacency = sparse.coo_matrix((np.ones(2 * len(edges)), (np.r_[edges[:, 0], edges[:, 1]],
                                                                 np.r_[edges[:, 1], edges[:, 0]])), shape=(len(v),) * 2)
        adjacency = (adjacency.tocsr() > 0).astype(float)
        return cls(v, f, smoothed_normals(v, f, np.clip(0.5 * radius, *NORMAL_RADIUS_MM)), vertex_areas(v, f),
                   radius, adjacency)

    def field_offsets(self, sigma_mm: float, rng: np.random.Generator) -> np.ndarray:
        """(V,) one draw of the smooth field at the vertices, of area-weighted RMS `sigma_mm`
        (before the limit)."""
        values = random_field(rng)(self.vertices - self.vertices.mean(axis=0))
        rms = weighted_rms(values, self.areas)
        return values * (sigma_mm / rms) if rms > 0 else np.zeros(len(self.vertices))

    def relaxed(self, moved: np.ndarray, rounds: int = RELAX_ROUNDS) -> tuple[np.ndarray, SurfaceReport, int]:
        """(vertices, their check, vertices relaxed): the faces of `moved` that intersect or fold,
        with their one-ring, moved halfway to their neighbours' mean twice per round until the
        surface passes `check_surface`, at most `rounds` rounds (a crease the offset pinched is
        rounded, as a reconstruction rounds it)."""
        degree = np.maximum(np.asarray(self.adjacency.sum(axis=1)).ravel(), 1.0)
        touched = np.zeros(len(moved), dtype=bool)
        report = check_surface(moved, self.faces)
        for _ in range(rounds):
            if report.simulation_ready:
                break
            bad = np.union1d(self.faces[self_intersecting_pairs(moved, self.faces).ravel()].ravel(),
                             sharp_fold_vertices(moved, self.faces))
            region = np.zeros(len(moved), dtype=bool)
            region[bad] = True
            region[self.adjacency[bad].indices] = True
            touched |= region
            for _ in range(2):
                moved = np.where(region[:, None], 0.5 * moved + 0.5 * (self.adjacency @ moved) / degree[:, None], moved)
            report = check_surface(moved, self.faces)
        return moved, report, int(touched.sum())


def draw_sample(base: BaseSurface, sigma_mm: float, seed: int, index: int, max_draws: int = MAX_DRAWS,
                displacement: Callable[[np.random.Generator], np.ndarray] | None = None,
                first_draw: int = 0, rejected: tuple[str, ...] = ()) -> Sample:
    """Sample `index` of the ensemble (module docstring), from draw `first_draw` on (a caller
    that rejects a draw later, e.g. for its caps, asks for the next one with its reasons in
    `rejected`). `displacement(rng) -> (V,) mm` replaces the random field (a known offset);
    sigma 0 gives the surface itself."""
    rejected = list(rejected)
    for draw in range(first_draw, max_draws):
        rng = np.random.default_rng((seed, index, draw))
        raw = (displacement(rng) if displacement is not None
               else base.field_offsets(sigma_mm, rng) if sigma_mm > 0 else np.zeros(len(base.vertices)))
        d = limited_offsets(np.asarray(raw, dtype=float), base.radius_mm)
        moved, report, relaxed = base.relaxed(base.vertices + d[:, None] * base.normals)
        if relaxed > MAX_RELAXED_FRACTION * len(moved):
            rejected.append(f"the offset pinched {relaxed} vertices, more than {MAX_RELAXED_FRACTION:.0%} of the surface")
            continue
        if report.simulation_ready:
            normal = np.einsum("ij,ij->i", moved - base.vertices, base.normals)
            return Sample(index, moved, normal, draw, weighted_rms(normal, base.areas),
                          float(np.max(np.abs(normal), initial=0.0)), relaxed, tuple(rejected))
        rejected.append("; ".join(report.reasons))
    raise ComputationError(
        f"sample {index + 1}: all {max_draws} draws of a {sigma_mm:g} mm RMS normal offset failed the surface "
        f"checks or moved a cap (last: {rejected[-1] if rejected else 'none'}). Give a smaller --sigma-mm (uncertainty.sigma_mm), or check the surface "
        "with `kidmesh validate`")


def ensemble(vertices: np.ndarray, faces: np.ndarray, sigma_mm: float, samples: int, seed: int = 0,
             max_draws: int = MAX_DRAWS) -> list[Sample]:
    """`samples` checked samples of the surface (module docstring)."""
    base = BaseSurface.of(vertices, faces)
    return [draw_sample(base, sigma_mm, seed, i, max_draws) for i in range(samples)]
