"""Derived quantities of a Taylor-Hood flow solution (SI in, SI out).

- Face flow: exact P2 flux of u . n over a tagged face, n outward (positive out of the domain).
- Face mean pressure: integral of the P1 pressure over the face / its area.
- Wall shear stress per wall triangle, from the P2 velocity gradient of the tetrahedron that owns
  it, at the triangle's centroid: t = mu (grad u + grad u^T) n, WSS = t - (t . n) n (Pa), with n
  the unit normal pointing INTO the fluid, so that WSS is the fluid's pull on the wall and points
  along the near-wall flow (the usual convention; the outward normal only flips the sign); nodal values are the area-weighted mean of the adjacent triangles. Statistics (mean, max,
  99th percentile) are area-weighted over the triangles' centroid values.
- Viscous dissipation: integral of 2 mu eps(u) : eps(u) over the volume (W), exact (degree 2).
- Reynolds number per cap: rho U D_h / mu with U = |Q| / A and D_h = 4 A / perimeter.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from cfd.boundary_conditions import ML_MIN_TO_M3_S, p2_face_flux, triangle_geometry
from cfd.fem.quadrature import tet_rule

if TYPE_CHECKING:
    from cfd.fem.space import P2P1Space
    from cfd.meshdir import TaggedMesh

CMH2O_PA = 98.0665
"""1 cmH2O in Pa."""

_CHUNK = 100_000
"""Tetrahedra per block in volume integrals (bounds the temporary (n, 10, 3) arrays)."""


@dataclass
class WallShear:
    """WSS on the wall. triangles (K, 3) vertex ids, areas (K,) m^2, normals (K, 3) outward,
    tri_wss (K, 3) Pa at the centroids; nodes (n,) vertex ids of the wall, node_wss (n, 3) Pa."""

    triangles: np.ndarray
    areas: np.ndarray
    normals: np.ndarray
    tri_wss: np.ndarray
    nodes: np.ndarray
    node_wss: np.ndarray

    @property
    def tri_magnitude(self) -> np.ndarray:
        return np.linalg.norm(self.tri_wss, axis=1)

    def statistics(self) -> dict[str, float]:
        """Area-weighted mean, max and area-weighted 99th percentile of |WSS| (Pa)."""
        mag = self.tri_magnitude
        return {"wss_mean_Pa": float(np.sum(mag * self.areas) / np.sum(self.areas)),
                "wss_max_Pa": float(mag.max()),
                "wss_p99_Pa": weighted_percentile(mag, self.areas, 99.0)}


def weighted_percentile(values: np.ndarray, weights: np.ndarray, percent: float) -> float:
    """The smallest value below which `percent` % of the total weight lies."""
    order = np.argsort(values)
    cumulative = np.cumsum(weights[order])
    k = np.searchsorted(cumulative, percent / 100.0 * cumulative[-1])
    return float(values[order][min(k, len(values) - 1)])


def face_mean_pressure(points: np.ndarray, pressure: np.ndarray, triangles: np.ndarray) -> float:
    """Area-weighted mean of the P1 pressure (n_vertices,) over triangles (K, 3) (exact)."""
    areas, _ = triangle_geometry(points, triangles)
    return float(np.sum(areas * pressure[triangles].mean(axis=1)) / np.sum(areas))


def face_perimeter(points: np.ndarray, triangles: np.ndarray) -> float:
    """Length of the rim of a triangulated patch: its edges used by one triangle only."""
    pairs = np.sort(triangles[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1)
    edges, counts = np.unique(pairs, axis=0, return_counts=True)
    rim = edges[counts == 1]
    return float(np.linalg.norm(points[rim[:, 0]] - points[rim[:, 1]], axis=1).sum())


def _bary_of_faces(tets: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """(K, 4) barycentric coordinates, in each owner tet (K, 4), of its face's centroid."""
    on_face = (tets[:, :, None] == triangles[:, None, :]).any(axis=2)
    if not np.all(on_face.sum(axis=1) == 3):
        raise ValueError("a wall triangle is not a face of the tetrahedron given as its owner")
    return on_face / 3.0


def wall_shear_stress(space: "P2P1Space", velocity: np.ndarray, mu: float, triangles: np.ndarray,
                      owner_tets: np.ndarray) -> WallShear:
    """WSS (Pa) on outward-wound wall triangles (K, 3) owned by tets (K,), velocity (n_p2, 3) m/s."""
    triangles = np.asarray(triangles, dtype=np.int64)
    areas, normals = triangle_geometry(space.points, triangles)
    bary = _bary_of_faces(space.tets[owner_tets], triangles)
    grad = space.velocity_gradient(velocity, owner_tets, bary)          # (K, 3, 3)
    inward = -normals
    traction = mu * np.einsum("kab,kb->ka", grad + grad.transpose(0, 2, 1), inward)
    wss = traction - np.einsum("ka,ka->k", traction, normals)[:, None] * normals
    nodes, local = np.unique(triangles, return_inverse=True)
    local = local.reshape(-1, 3)
    weight = np.bincount(local.ravel(), weights=np.repeat(areas, 3), minlength=len(nodes))
    node_wss = np.stack([np.bincount(local.ravel(), weights=np.repeat(areas * wss[:, a], 3),
                                     minlength=len(nodes)) for a in range(3)], axis=1)
    return WallShear(triangles, areas, normals, wss, nodes, node_wss / weight[:, None])


def _volume_blocks(space: "P2P1Space"):
    bary, weights = tet_rule(2)
    nq = len(weights)
    for start in range(0, space.n_tets, _CHUNK):
        ids = np.arange(start, min(start + _CHUNK, space.n_tets))
        yield (np.repeat(ids, nq), np.tile(bary, (len(ids), 1)),
               (space.volumes[ids][:, None] * weights[None, :]).ravel())


def viscous_dissipation(space: "P2P1Space", velocity: np.ndarray, mu: float) -> float:
    """Integral of 2 mu eps(u) : eps(u) over the domain (W for Pa.s, m/s, m); exact for P2."""
    total = 0.0
    for tet_ids, bary, w in _volume_blocks(space):
        grad = space.velocity_gradient(velocity, tet_ids, bary)
        eps = 0.5 * (grad + grad.transpose(0, 2, 1))
        total += float(np.einsum("n,nab,nab->", w, eps, eps))
    return 2.0 * mu * total


def velocity_statistics(space: "P2P1Space", velocity: np.ndarray) -> dict[str, float]:
    """Max |u| over the P2 nodes; volume-weighted mean |u| (4-point rule per tet); m/s."""
    total = 0.0
    for tet_ids, bary, w in _volume_blocks(space):
        total += float(np.sum(w * np.linalg.norm(space.interpolate_p2(velocity, tet_ids, bary), axis=1)))
    return {"velocity_max_m_s": float(np.linalg.norm(velocity, axis=1).max()),
            "velocity_mean_m_s": total / float(space.volumes.sum())}


def face_quantities(space: "P2P1Space", mesh: "TaggedMesh", velocity: np.ndarray, pressure: np.ndarray,
                    mu: float, rho: float) -> dict[str, dict[str, Any]]:
    """Per face name: role, flow (m^3/s and mL/min, positive out), mean pressure (Pa, cmH2O),
    area (mm^2) and, for caps, hydraulic diameter (mm), mean speed (m/s) and Reynolds number."""
    out: dict[str, dict[str, Any]] = {}
    for info in mesh.faces:
        tris = mesh.triangles_of(info.id)
        q = p2_face_flux(space.points, tris, space.face_p2(tris), velocity)
        area = float(triangle_geometry(space.points, tris)[0].sum())
        p_mean = face_mean_pressure(space.points, pressure, tris)
        entry: dict[str, Any] = {"role": info.role, "id": int(info.id), "flow_m3_s": q,
                                 "flow_mL_min": q / ML_MIN_TO_M3_S, "mean_pressure_Pa": p_mean,
                                 "mean_pressure_cmH2O": p_mean / CMH2O_PA, "area_mm2": area * 1e6}
        if info.role != "wall":
            d_h = 4.0 * area / face_perimeter(space.points, tris)
            speed = abs(q) / area
            entry.update(hydraulic_diameter_mm=d_h * 1e3, mean_velocity_m_s=speed,
                         reynolds=rho * speed * d_h / mu)
        out[info.name] = entry
    return out


def summarize_flow(space: "P2P1Space", mesh: "TaggedMesh", velocity: np.ndarray, pressure: np.ndarray,
                   mu: float, rho: float) -> tuple[dict[str, Any], WallShear]:
    """The physical part of summary.json and the wall shear field.

    Pressure drop = area-weighted mean pressure over all inlets minus that over all outlets.
    Inflow = minus the sum of the inlet flows (positive); resistance = drop / inflow.
    Mass-balance error = |sum of the flows through every face| / inflow.
    """
    faces = face_quantities(space, mesh, velocity, pressure, mu, rho)

    def pooled_pressure(role: str) -> float:
        sel = [f for f in faces.values() if f["role"] == role]
        return sum(f["mean_pressure_Pa"] * f["area_mm2"] for f in sel) / sum(f["area_mm2"] for f in sel)

    inflow = -sum(f["flow_m3_s"] for f in faces.values() if f["role"] == "inlet")
    if not inflow > 0:
        raise ValueError("the solution carries no inflow through the inlets")
    drop = pooled_pressure("inlet") - pooled_pressure("outlet")
    wall_ids = [f.id for f in mesh.faces_with_role("wall")]
    on_wall = np.isin(mesh.boundary_face_ids, wall_ids)
    wss = wall_shear_stress(space, velocity, mu, mesh.boundary_faces[on_wall],
                            mesh.boundary_face_tets[on_wall])
    re_out = max(f["reynolds"] for f in faces.values() if f["role"] == "outlet")
    re_caps = max(f["reynolds"] for f in faces.values() if f["role"] != "wall")
    summary: dict[str, Any] = {
        "pressure_drop_Pa": drop,
        "pressure_drop_cmH2O": drop / CMH2O_PA,
        "inflow_mL_min": inflow / ML_MIN_TO_M3_S,
        "inflow_m3_s": inflow,
        "resistance_Pa_s_per_mL": drop / (inflow * 1e6),
        "resistance_Pa_s_per_m3": drop / inflow,
        "mass_balance_error": abs(sum(f["flow_m3_s"] for f in faces.values())) / inflow,
        "reynolds": re_out,
        "reynolds_max_over_caps": re_caps,
        "reynolds_definition": "rho U D_h / mu at the outlet (largest over outlets), U = |Q|/A, "
                               "D_h = 4A/perimeter; reynolds_max_over_caps: largest over inlets and outlets",
        "dissipation_W": viscous_dissipation(space, velocity, mu),
        **velocity_statistics(space, velocity),
        **wss.statistics(),
        "wss_definition": "mu (grad u + grad u^T) n minus its normal part, at wall-triangle centroids; "
                          "mean and p99 area-weighted over triangles",
        "volume_mm3": float(space.volumes.sum()) * 1e9,
        "faces": faces,
    }
    return summary, wss
