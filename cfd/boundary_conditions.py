"""Velocity boundary conditions of a tagged mesh on the Taylor-Hood P2 space (SI units).

- Walls: no-slip, u = 0 on every P2 dof of every wall triangle (vertices and edge midpoints).
  Cap rims belong to the wall, so rim dofs get zero velocity whatever the inflow.
- Inlets, prescribed total flow rate: split over the inlets by area; on each inlet a parabolic
  profile that works on any (planar) face shape: the P2 solution phi of -Lap(phi) = 1 on the
  cap's own triangles, phi = 0 on its rim (on a disc this is the Poiseuille paraboloid
  (R^2 - r^2)/4 exactly up to the facets), scaled so that the discrete flux through the cap's
  triangles equals the face's share; u = -s phi n (n the cap's outward unit normal).
- Inlets, prescribed uniform velocity (the paper's 1e-4 m/s): u = -U n on the cap's dofs off the
  rim (a plug; the rim is no-slip, so the flux is slightly below U * area).
- Inlets, a profile from a file (`cfd.inflow_profile`): the inward speed per cap vertex, edge dofs
  from a local quadratic fit, used as given or scaled by one factor to a total flow rate.
- Outlets are natural (do-nothing, or a resistance handled by the solver): no Dirichlet data.

P2 flux identity used throughout: on a flat triangle of area A the P2 vertex basis functions
integrate to 0 and the edge ones to A/3, so the flux of a P2 field u through a triangle with unit
normal n is exactly (A/3) * sum over its 3 edge dofs of u . n.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Optional

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from cfd.fem.elements import TRIANGLE_EDGES, p2_triangle_grad_bary
from cfd.inflow_profile import quadratic_midpoint_values
from foundation.errors import InputError
from foundation.values import positive_finite

if TYPE_CHECKING:
    from cfd.fem.space import P2P1Space
    from cfd.inflow_profile import NodeProfile
    from cfd.meshdir import TaggedMesh

ML_MIN_TO_M3_S = 1e-6 / 60.0
"""1 mL/min in m^3/s."""

MAX_CAP_NONPLANARITY = 0.2
"""Largest distance of a cap vertex from the cap's mean plane, relative to its equivalent radius
sqrt(A/pi), accepted for an inlet: fTetWild moves cap rims by a small fraction of its envelope;
a larger deviation means the face is not a cap and a profile along one normal makes no sense."""

@dataclass(frozen=True)
class Inflow:
    """The inflow prescription: a total flow rate over all inlets (m^3/s, parabolic profiles, or
    the shape of a profile file), a uniform inlet speed (m/s, plug profile), or a profile file's
    speeds as given. Build it with `Inflow.from_user`."""

    kind: str            # "flow_rate", "velocity" or "profile"
    value: float         # m^3/s for "flow_rate", m/s for "velocity", 1 (the file's scale) for "profile"
    profile: Optional["NodeProfile"] = None    # speeds per inlet vertex (`cfd.inflow_profile`)

    @classmethod
    def from_user(cls, flow_rate_ml_min: float | None, inlet_velocity_m_s: float | None,
                  profile: Optional["NodeProfile"] = None) -> "Inflow":
        """Exactly one of a flow rate (mL/min, > 0), an inlet speed (m/s, > 0) or a profile; a
        profile with a flow rate is scaled to it. InputError else."""
        if profile is not None:
            if inlet_velocity_m_s is not None:
                raise InputError("an inflow profile file gives the inlet speeds: leave the uniform inlet velocity "
                                 "out (a flow rate with it scales the profile)")
            if flow_rate_ml_min is None:
                return cls("profile", 1.0, profile)
            q = positive_finite(flow_rate_ml_min, "flow rate (mL/min)")
            return cls("flow_rate", q * ML_MIN_TO_M3_S, profile)
        if (flow_rate_ml_min is None) == (inlet_velocity_m_s is None):
            raise InputError("give exactly one of a flow rate (mL/min) or a uniform inlet velocity (m/s)")
        if flow_rate_ml_min is not None:
            q = positive_finite(flow_rate_ml_min, "flow rate (mL/min)")
            return cls("flow_rate", q * ML_MIN_TO_M3_S)
        return cls("velocity", positive_finite(inlet_velocity_m_s, "inlet velocity (m/s)"))

    def as_dict(self) -> dict:
        from_file = {} if self.profile is None else {"profile_file": self.profile.record()}
        if self.kind == "flow_rate":
            shape = ("from the profile file, scaled to the flow rate" if self.profile is not None
                     else "parabolic (Poisson on each cap)")
            return {"kind": "flow_rate", "profile": shape, "flow_rate_mL_min": self.value / ML_MIN_TO_M3_S,
                    "flow_rate_m3_s": self.value, **from_file}
        if self.kind == "profile":
            return {"kind": "profile", "profile": "from the profile file, speeds as given, no-slip rim",
                    **from_file}
        return {"kind": "velocity", "profile": "uniform (plug), no-slip rim",
                "inlet_velocity_m_s": self.value}


def checked_outlet_resistance(value: object) -> float:
    """The outlet resistance in Pa.s/mL, a finite number >= 0 (0: a do-nothing outlet)."""
    what = "outlet resistance (Pa.s/mL)"
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InputError(f"{what} must be a number, got {value!r}") from None
    if not np.isfinite(v) or v < 0:
        raise InputError(f"{what} must be a non-negative finite number, got {value!r}")
    return v


@dataclass
class DirichletBC:
    """Dirichlet data on P2 dofs: dofs (k,) int64 unique, values (k, 3) m/s.

    inlet_flow_m3_s: per inlet name, the discrete volumetric flow INTO the domain that the data
    imposes (P2-exact flux). inlet_normal: the unit outward normal used for each inlet.
    """

    dofs: np.ndarray
    values: np.ndarray
    inlet_flow_m3_s: dict[str, float] = field(default_factory=dict)
    inlet_normal: dict[str, np.ndarray] = field(default_factory=dict)
    inlet_nonplanarity: dict[str, float] = field(default_factory=dict)
    n_wall_dofs: int = 0
    profile_rim_speed_max_m_s: float | None = None   # the largest |speed| a profile file gave on the rim

    @property
    def total_inflow_m3_s(self) -> float:
        return float(sum(self.inlet_flow_m3_s.values()))


def triangle_geometry(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Areas (K,) and unit right-hand normals (K, 3) of triangles (K, 3) of `points` (n, 3)."""
    x = points[triangles]
    cross = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    return 0.5 * norm, cross / np.where(norm > 0, norm, 1.0)[:, None]


def cap_frame(points: np.ndarray, triangles: np.ndarray) -> tuple[np.ndarray, float, float]:
    """Area-weighted unit normal (3,), area, and non-planarity of a cap: the largest distance of
    a vertex from the mean plane divided by sqrt(area / pi)."""
    areas, normals = triangle_geometry(points, triangles)
    area = float(areas.sum())
    normal = (areas[:, None] * normals).sum(axis=0)
    norm = np.linalg.norm(normal)
    if area <= 0 or norm <= 1e-12 * area:
        return np.zeros(3), area, np.inf
    normal /= norm
    centroid = (areas[:, None] * points[triangles].mean(axis=1)).sum(axis=0) / area
    verts = np.unique(triangles)
    deviation = np.abs((points[verts] - centroid) @ normal).max()
    return normal, area, float(deviation / np.sqrt(area / np.pi))


def _p2_triangle_gradients(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tangential barycentric gradients (K, 3, 3) and areas (K,) of flat triangles x (K, 3, 3)."""
    e1, e2 = x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]
    jac = np.stack([e1, e2], axis=2)                         # (K, 3, 2)
    gram = np.einsum("kia,kib->kab", jac, jac)
    pinv = np.linalg.solve(gram, jac.transpose(0, 2, 1))    # (K, 2, 3): grad lambda_1, lambda_2
    grad = np.empty((len(x), 3, 3))
    grad[:, 1:] = pinv
    grad[:, 0] = -pinv.sum(axis=1)
    area = 0.5 * np.sqrt(np.linalg.det(gram))
    return grad, area


def p2_cap_stiffness(coords: np.ndarray, tri6: np.ndarray) -> tuple[sp.csr_matrix, np.ndarray]:
    """P2 stiffness matrix (integral of grad phi_i . grad phi_j) and load vector (integral of
    phi_i) on a triangulated surface.

    coords: (n, 3) node coordinates of the local P2 dofs; tri6: (K, 6) local dofs per triangle,
    3 vertices then edges (0,1), (1,2), (2,0). Each triangle is treated as flat (affine P2).
    The degree-2 edge-midpoint rule is exact for the stiffness (gradients are linear).
    """
    x = coords[tri6[:, :3]]
    grad_lam, area = _p2_triangle_gradients(x)
    if np.any(area <= 0):
        raise InputError(f"{int((area <= 0).sum())} degenerate (zero-area) cap triangles")
    mids = np.array([[0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]])   # barycentric, q = 3
    dphi = p2_triangle_grad_bary(mids)                        # d phi / d lambda, (q, 6, 3)
    grads = np.einsum("qil,klx->kqix", dphi, grad_lam)        # (K, q, 6, 3)
    local = np.einsum("kqix,kqjx->kij", grads, grads) * (area / 3.0)[:, None, None]
    rows = np.repeat(tri6, 6, axis=1).ravel()
    cols = np.tile(tri6, (1, 6)).ravel()
    n = len(coords)
    stiffness = sp.coo_matrix((local.ravel(), (rows, cols)), shape=(n, n)).tocsr()
    load = np.bincount(tri6[:, 3:].ravel(), weights=np.repeat(area / 3.0, 3), minlength=n)
    return stiffness, load


def rim_mask(tri6: np.ndarray, n: int) -> np.ndarray:
    """(n,) True on the local dofs of the cap's rim: edge dofs used by one triangle only, and the
    vertices of those edges."""
    counts = np.bincount(tri6[:, 3:].ravel(), minlength=n)
    on_rim = (counts[tri6[:, 3:]] == 1)                      # (K, 3) per local edge
    mask = np.zeros(n, dtype=bool)
    mask[tri6[:, 3:][on_rim]] = True
    ends = tri6[:, :3][:, TRIANGLE_EDGES]                        # (K, 3, 2)
    mask[ends[on_rim].ravel()] = True
    return mask


def poisson_profile(coords: np.ndarray, tri6: np.ndarray) -> np.ndarray:
    """(n,) P2 solution of -Lap(phi) = 1 on the triangulated cap, phi = 0 on its rim.

    coords (n, 3) and tri6 (K, 6) as in `p2_cap_stiffness`; units of phi are length^2.
    """
    n = len(coords)
    stiffness, load = p2_cap_stiffness(coords, tri6)
    rim = rim_mask(tri6, n)
    if rim.all() or not rim.any():
        raise InputError("a cap must be a triangulated disc-like patch with a rim and interior dofs")
    free = np.flatnonzero(~rim)
    phi = np.zeros(n)
    phi[free] = spla.spsolve(stiffness[free][:, free].tocsc(), load[free])
    return phi


def p2_face_flux(points: np.ndarray, triangles: np.ndarray, tri6: np.ndarray,
                 velocity: np.ndarray) -> float:
    """Exact flux (integral of u . n, n the triangles' right-hand normals) of a P2 field.

    points (n, 3) vertex coordinates; triangles (K, 3); tri6 (K, 6) the dofs indexing
    `velocity` (n_dofs, 3): edges (0,1), (1,2), (2,0). In length^2 x velocity units.
    """
    areas, normals = triangle_geometry(points, triangles)
    u_edges = velocity[tri6[:, 3:]]                          # (K, 3, 3)
    return float(np.einsum("k,kj,kej->", areas / 3.0, normals, u_edges))


def _localise(face_dofs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    unique, inverse = np.unique(face_dofs, return_inverse=True)
    return unique, inverse.reshape(face_dofs.shape)


def _vertex_profile(space: "P2P1Space", triangles: np.ndarray, dofs: np.ndarray, vertex_speeds: np.ndarray,
                    name: str) -> np.ndarray:
    """(k,) speeds at the P2 dofs of one cap from (n_vertices,) vertex speeds: edge dofs from the
    local quadratic fit of `cfd.inflow_profile.quadratic_midpoint_values`."""
    n_v = space.n_vertices
    vertex = dofs < n_v
    verts, local_tris = np.unique(triangles, return_inverse=True)
    given = vertex_speeds[verts]
    if not np.isfinite(given).all():
        raise InputError(f"inlet face {name!r} has nodes without a speed in the inflow profile")
    ends = np.searchsorted(verts, space.edges[dofs[~vertex] - n_v])
    shape = np.empty(len(dofs))
    shape[vertex] = vertex_speeds[dofs[vertex]]
    shape[~vertex] = quadratic_midpoint_values(space.points[verts], local_tris.reshape(-1, 3), given, ends)
    return shape


def inlet_profile(space: "P2P1Space", triangles: np.ndarray, inflow: Inflow, flow_share_m3_s: float,
                  name: str = "inlet", no_slip_dofs: np.ndarray | None = None,
                  vertex_speeds: np.ndarray | None = None
                  ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray, float]:
    """Dirichlet data of one inlet face.

    triangles (K, 3) outward-wound vertex ids (metres in `space`). With `vertex_speeds`
    ((n_vertices,) inward m/s, 0 on the walls), that profile (edge dofs fitted) as given;
    else for inflow.kind "flow_rate", a Poisson (parabolic) profile scaled to carry
    `flow_share_m3_s` into the domain, and for "velocity", a plug of speed inflow.value off the
    rim. Dofs in `no_slip_dofs` (the walls) are set to zero before the flux is measured, so the
    returned flux is the one imposed.
    Returns (dofs (k,), values (k, 3) m/s, imposed inflow m^3/s, unit outward normal (3,),
    non-planarity).
    """
    normal, area, nonplanar = cap_frame(space.points, triangles)
    if not np.isfinite(nonplanar) or nonplanar > MAX_CAP_NONPLANARITY:
        raise InputError(f"inlet face {name!r} is not planar (vertices up to {nonplanar:.2f} x its "
                         f"equivalent radius off its mean plane; limit {MAX_CAP_NONPLANARITY}): "
                         "an inlet must be a flat cap")
    dofs, tri6 = _localise(space.face_p2(triangles))
    coords = space.p2_coords[dofs]
    if vertex_speeds is not None:
        shape = _vertex_profile(space, triangles, dofs, vertex_speeds, name)
    elif inflow.kind == "flow_rate":
        shape = poisson_profile(coords, tri6)
    else:
        shape = (~rim_mask(tri6, len(dofs))).astype(np.float64)
    if no_slip_dofs is not None:
        shape[np.isin(dofs, no_slip_dofs)] = 0.0
    values = -shape[:, None] * normal[None, :]
    unit_inflow = -p2_face_flux(space.points, triangles, tri6, values)
    if not unit_inflow > 0:
        if vertex_speeds is not None:
            raise InputError(f"the inflow profile gives inlet face {name!r} no net inflow: its values are the "
                             "speed INTO the domain (m/s), so they must add up to a positive flow")
        raise InputError(f"inlet face {name!r} carries no flow with its profile (is it wound outward?)")
    if vertex_speeds is not None:
        imposed = unit_inflow
    elif inflow.kind == "flow_rate":
        values *= flow_share_m3_s / unit_inflow
        imposed = flow_share_m3_s
    else:
        values *= inflow.value
        imposed = unit_inflow * inflow.value
    return dofs, values, float(imposed), normal, nonplanar


def build_dirichlet(space: "P2P1Space", mesh: "TaggedMesh", inflow: Inflow) -> DirichletBC:
    """No-slip walls plus inflow on every inlet of `mesh` (its vertex ids index `space`).

    The total flow rate is split over the inlets in proportion to their areas (measured on the
    mesh triangles), or, with a profile file, in the file's proportions (one scale factor for
    all inlets). Wall dofs override inlet dofs (the rims). Raises InputError on a tagged face
    without triangles, a non-planar inlet, an inlet carrying no flow, or no wall at all.
    """
    for info in mesh.faces:
        if not np.any(mesh.boundary_face_ids == info.id):
            raise InputError(f"face {info.name!r} (id {info.id}) is listed in faces.json but has no "
                             "triangles in the mesh")
    wall_ids = [f.id for f in mesh.faces_with_role("wall")]
    wall_tris = mesh.boundary_faces[np.isin(mesh.boundary_face_ids, wall_ids)]
    if len(wall_tris) == 0:
        raise InputError("the mesh has no wall triangles (no face with role 'wall')")
    wall_dofs = np.unique(space.face_p2(wall_tris))
    speeds, rim_speed = None, None
    if inflow.profile is not None:
        speeds = inflow.profile.vertex_speeds(space.n_vertices)
        wall_vertices = wall_dofs[wall_dofs < space.n_vertices]
        given = speeds[wall_vertices][np.isfinite(speeds[wall_vertices])]
        rim_speed = float(np.abs(given).max()) if len(given) else 0.0
        speeds[wall_vertices] = 0.0
    inlets = mesh.faces_with_role("inlet")
    areas = np.array([triangle_geometry(space.points, mesh.triangles_of(f.id))[0].sum() for f in inlets])
    shares = inflow.value * areas / areas.sum() if inflow.kind == "flow_rate" else np.zeros(len(inlets))
    all_dofs, all_values = [wall_dofs], [np.zeros((len(wall_dofs), 3))]
    flows, normals, nonplanar = {}, {}, {}
    for info, share in zip(inlets, shares):
        dofs, values, imposed, normal, dev = inlet_profile(space, mesh.triangles_of(info.id), inflow,
                                                            float(share), info.name, wall_dofs, speeds)
        keep = ~np.isin(dofs, wall_dofs)
        all_dofs.append(dofs[keep])
        all_values.append(values[keep])
        flows[info.name], normals[info.name], nonplanar[info.name] = imposed, normal, dev
    dofs = np.concatenate(all_dofs)
    values = np.vstack(all_values)
    if speeds is not None and inflow.kind == "flow_rate":     # the file's shape and split, one factor
        factor = inflow.value / sum(flows.values())
        values *= factor
        flows = {k: v * factor for k, v in flows.items()}
    unique, first = np.unique(dofs, return_index=True)
    if len(unique) != len(dofs):
        raise InputError("two inlet faces share P2 dofs off a wall rim: inlets must be separated by wall")
    return DirichletBC(dofs=unique, values=values[first], inlet_flow_m3_s=flows, inlet_normal=normals,
                       inlet_nonplanarity=nonplanar, n_wall_dofs=int(len(wall_dofs)),
                       profile_rim_speed_max_m_s=rim_speed)
