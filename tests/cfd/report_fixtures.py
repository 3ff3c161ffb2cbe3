"""Realistic pre/post-operative flow results for the report tests, made without the solver.

The collecting system is an axisymmetric bulb (renal pelvis) on a narrow tube (ureter at the
ureteropelvic junction), axis z, in mm: the outlet cap at z = 0, the top cap at z = L split into
two half-disc inlets (two calyceal openings). It is meshed with structured tetrahedra (a square grid
mapped onto the disc in every section) and tagged geometrically. The fields are the slowly-varying-tube (lubrication) Stokes solution:
stream function psi = Q/(2 pi) (2 eta^2 - eta^4), eta = r / R(z), so that

    u_z = -2Q/(pi R^2) (1 - eta^2),   u_r = -2Q/(pi R^2) (eta - eta^3) R'(z),
    p(z) = int_0^z 8 mu Q / (pi R^4) dz',   |WSS| = 4 mu Q / (pi R^3)  (along the wall, downward)

which is divergence free, zero on the wall and Poiseuille in every section. Pre-operative:
pelvis radius 12 mm, UPJ radius 1 mm; post-operative (after pyeloplasty): 8 mm and 2 mm.
Built once per test process into a temporary folder.
"""
from __future__ import annotations

import atexit
import functools
import json
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyvista as pv

from cfd.meshdir import TaggedMesh, boundary_faces_of_tets, write_mesh_dir
from foundation.geometry import orient_tets_positive, tet_signed_volumes
from tests.cfd.tube import face_info
from foundation.provenance import provenance
from kidmesh.cli import main

CMH2O = 98.0665


@dataclass(frozen=True)
class Shape:
    """Profile R(z) = r_u on [0, z1], then r_u + (r_in - r_u) t^2 + (R_p - r_u) sin^2(pi t)."""

    upj_radius: float
    pelvis_radius: float
    inlet_radius: float
    tube_length: float
    length: float

    def radius(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        t = np.clip((z - self.tube_length) / (self.length - self.tube_length), 0.0, 1.0)
        return (self.upj_radius + (self.inlet_radius - self.upj_radius) * t ** 2
                + (self.pelvis_radius - self.upj_radius) * np.sin(np.pi * t) ** 2)

    def slope(self, z: np.ndarray) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        span = self.length - self.tube_length
        t = (z - self.tube_length) / span
        inside = (t > 0) & (t < 1)
        d = (2 * (self.inlet_radius - self.upj_radius) * t
             + (self.pelvis_radius - self.upj_radius) * np.pi * np.sin(2 * np.pi * t)) / span
        return np.where(inside, d, 0.0)


PRE = Shape(upj_radius=1.0, pelvis_radius=12.0, inlet_radius=4.0, tube_length=10.0, length=40.0)
MESH_EDGES_MM = (0.8, 1.2, 1.8)
POST = Shape(upj_radius=2.0, pelvis_radius=8.0, inlet_radius=4.0, tube_length=10.0, length=36.0)
# the virtual post of a pyeloplasty on PRE: its UPJ widened to the ureter's radius, the pelvis kept
VIRTUAL = Shape(upj_radius=1.6, pelvis_radius=12.0, inlet_radius=4.0, tube_length=10.0, length=40.0)


def revolution_surface(shape: Shape, n_theta: int = 32, n_z: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """Closed, outward-wound triangle surface of the profile with flat end caps (mm)."""
    z = np.linspace(0.0, shape.length, n_z)
    r = shape.radius(z)
    theta = np.linspace(0.0, 2 * np.pi, n_theta, endpoint=False)
    ring = np.stack([np.cos(theta), np.sin(theta)], axis=1)
    side = np.concatenate([np.column_stack([ri * ring, np.full(n_theta, zi)]) for zi, ri in zip(z, r)])
    points = np.vstack([side, [[0.0, 0.0, 0.0], [0.0, 0.0, shape.length]]])
    bottom, top = len(side), len(side) + 1
    i = np.arange(n_z - 1)[:, None] * n_theta
    j = np.arange(n_theta)[None, :]
    a, b = i + j, i + (j + 1) % n_theta
    c, d = a + n_theta, b + n_theta
    quads = np.concatenate([np.stack([a, b, d], -1).reshape(-1, 3), np.stack([a, d, c], -1).reshape(-1, 3)])
    jj = np.arange(n_theta)
    cap_bottom = np.column_stack([np.full(n_theta, bottom), (jj + 1) % n_theta, jj])
    last = (n_z - 1) * n_theta
    cap_top = np.column_stack([np.full(n_theta, top), last + jj, last + (jj + 1) % n_theta])
    return points, np.vstack([quads, cap_bottom, cap_top]).astype(np.int64)


def structured_tets(shape: Shape, n_xy: int = 10, n_z: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """A structured tetrahedral mesh of the shape: an n_xy x n_xy square grid mapped onto the
    disc (elliptical grid mapping), scaled by R(z), each hexahedron cut into 6 Kuhn tetrahedra.
    Deterministic and much faster than meshing the surface with pytetwild."""
    g = np.linspace(-1.0, 1.0, n_xy + 1)
    u, v = np.meshgrid(g, g, indexing="ij")
    disc = np.stack([u * np.sqrt(1 - v ** 2 / 2), v * np.sqrt(1 - u ** 2 / 2)], axis=-1).reshape(-1, 2)
    z = np.linspace(0.0, shape.length, n_z + 1)
    r = shape.radius(z)
    points = np.concatenate([np.column_stack([ri * disc, np.full(len(disc), zi)]) for zi, ri in zip(z, r)])
    idx = np.arange(len(points)).reshape(n_z + 1, n_xy + 1, n_xy + 1)
    k, i, j = (a.ravel() for a in np.meshgrid(np.arange(n_z), np.arange(n_xy), np.arange(n_xy), indexing="ij"))
    corners = np.array([[(c >> 2) & 1, (c >> 1) & 1, c & 1] for c in range(8)])
    hexes = np.stack([idx[k + dk, i + di, j + dj] for dk, di, dj in corners], axis=1)
    kuhn = np.array([[0, 4, 6, 7], [0, 4, 5, 7], [0, 2, 6, 7], [0, 2, 3, 7], [0, 1, 5, 7], [0, 1, 3, 7]])
    tets = hexes[:, kuhn].reshape(-1, 4).astype(np.int64)
    return points, orient_tets_positive(points, tets)[0]


def tagged_mesh(shape: Shape) -> TaggedMesh:
    """The shape meshed and tagged: wall (1), inlet_a (x < 0) (2), inlet_b (3), outlet (4)."""
    nodes, tets = structured_tets(shape)
    bfaces, owners = boundary_faces_of_tets(tets)
    tri = nodes[bfaces]
    cent = tri.mean(axis=1)
    nz = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    nz = nz[:, 2] / np.linalg.norm(nz, axis=1)
    tol = 1e-9 * shape.length
    ids = np.ones(len(bfaces), dtype=np.int64)
    on_top = (np.abs(cent[:, 2] - shape.length) < tol) & (nz > 0.99)
    ids[on_top & (cent[:, 0] < -tol)] = 2
    ids[on_top & (cent[:, 0] > tol)] = 3
    ids[(np.abs(cent[:, 2]) < tol) & (nz < -0.99)] = 4
    names = {1: ("wall", "wall"), 2: ("inlet_a", "inlet"), 3: ("inlet_b", "inlet"), 4: ("outlet", "outlet")}
    infos = [face_info(n, i, role, nodes, bfaces[ids == i]) for i, (n, role) in names.items()]
    return TaggedMesh(nodes, tets, bfaces, ids, owners, infos, provenance={"fixture": "bulb-plus-tube"})


def lubrication_fields(shape: Shape, points_mm: np.ndarray, flow_ml_min: float, mu: float
                       ) -> tuple[np.ndarray, np.ndarray]:
    """(velocity (N,3) m/s, pressure (N,) Pa) at `points_mm` for inflow `flow_ml_min` (downward)."""
    q = flow_ml_min * 1e-6 / 60.0
    x, y, z = points_mm.T
    big_r = shape.radius(z) * 1e-3
    r = np.hypot(x, y) * 1e-3
    eta = np.clip(r / big_r, 0.0, 1.0)
    scale = 2 * q / (np.pi * big_r ** 2)
    uz = -scale * (1 - eta ** 2)
    ur = -scale * (eta - eta ** 3) * shape.slope(z)
    with np.errstate(invalid="ignore", divide="ignore"):
        cos_t = np.where(r > 0, x * 1e-3 / r, 0.0)
        sin_t = np.where(r > 0, y * 1e-3 / r, 0.0)
    velocity = np.column_stack([ur * cos_t, ur * sin_t, uz])
    zz = np.linspace(0.0, shape.length, 2001)
    dpdz = 8 * mu * q / (np.pi * (shape.radius(zz) * 1e-3) ** 4)
    p_grid = np.concatenate([[0.0], np.cumsum(0.5 * (dpdz[1:] + dpdz[:-1]) * np.diff(zz) * 1e-3)])
    return velocity, np.interp(z, zz, p_grid)


def wall_shear(shape: Shape, points_mm: np.ndarray, flow_ml_min: float, mu: float) -> np.ndarray:
    """(N,3) WSS vectors in Pa on wall points: 4 mu Q / (pi R^3) along the downward meridian."""
    q = flow_ml_min * 1e-6 / 60.0
    x, y, z = points_mm.T
    mag = 4 * mu * q / (np.pi * (shape.radius(z) * 1e-3) ** 3)
    r = np.maximum(np.hypot(x, y), 1e-12)
    tangent = np.column_stack([shape.slope(z) * x / r, shape.slope(z) * y / r, np.ones_like(z)])
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    return -mag[:, None] * tangent


def _polydata(points: np.ndarray, tris: np.ndarray):
    used, local = np.unique(tris, return_inverse=True)
    poly = pv.PolyData(points[used], np.hstack([np.full((len(tris), 1), 3), local.reshape(-1, 3)]).ravel())
    return poly, used


def _volume_mean(mesh: TaggedMesh, values: np.ndarray) -> float:
    """Volume average of a P1 point field (mean of the 4 vertex values per tetrahedron)."""
    vol = tet_signed_volumes(mesh.points_mm, mesh.tets)
    return float((values[mesh.tets].mean(axis=1) * vol).sum() / vol.sum())


def write_results(shape: Shape, mesh: TaggedMesh, out: Path, *, flow_ml_min: float = 1.0,
                  mu: float = 0.002, rho: float = 1050.0) -> dict:
    """result.vtu, wall.vtp and summary.json (the solver's contract) of the analytic fields."""
    out.mkdir(parents=True, exist_ok=True)
    vel, pres = lubrication_fields(shape, mesh.points_mm, flow_ml_min, mu)
    cells = np.hstack([np.full((len(mesh.tets), 1), 4), mesh.tets]).ravel()
    grid = pv.UnstructuredGrid(cells, np.full(len(mesh.tets), pv.CellType.TETRA, np.uint8), mesh.points_mm)
    grid.point_data["Velocity"] = vel
    grid.point_data["Pressure"] = pres
    grid.point_data["VelocityMagnitude"] = np.linalg.norm(vel, axis=1)
    grid.save(out / "result.vtu")
    wall, used = _polydata(mesh.points_mm, mesh.triangles_of(1))
    wss = wall_shear(shape, mesh.points_mm[used], flow_ml_min, mu)
    wall.point_data["WSS"] = wss
    wall.point_data["WSS_magnitude"] = np.linalg.norm(wss, axis=1)
    wall.point_data["Pressure"] = pres[used]
    wall.save(out / "wall.vtp")

    def mean_p(fid):
        tris = mesh.triangles_of(fid)
        tri = mesh.points_mm[tris]
        a = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        return float((pres[tris].mean(axis=1) * a).sum() / a.sum())

    inlets = mesh.faces_with_role("inlet")
    in_area = sum(f.area_mm2 for f in inlets)
    faces = {}
    for f in mesh.faces:
        share = f.area_mm2 / in_area if f.role == "inlet" else 0.0
        flow = {"inlet": -flow_ml_min * share, "outlet": flow_ml_min, "wall": 0.0}[f.role]
        faces[f.name] = {"role": f.role, "flow_mL_min": flow, "mean_pressure_Pa": mean_p(f.id),
                         "area_mm2": f.area_mm2}
    p_in = sum(faces[f.name]["mean_pressure_Pa"] * f.area_mm2 for f in inlets) / in_area
    dp = p_in - faces["outlet"]["mean_pressure_Pa"]
    mags = wall.point_data["WSS_magnitude"]
    q_si = flow_ml_min * 1e-6 / 60
    outlet = mesh.face("outlet")
    u_out = q_si / (outlet.area_mm2 * 1e-6)
    summary = {
        "pressure_drop_Pa": dp, "pressure_drop_cmH2O": dp / CMH2O, "faces": faces,
        "mass_balance_error": 0.0, "wss_mean_Pa": float(mags.mean()), "wss_max_Pa": float(mags.max()),
        "wss_p99_Pa": float(np.percentile(mags, 99)), "resistance_Pa_s_per_mL": dp / (flow_ml_min / 60),
        "reynolds": rho * u_out * 2 * outlet.radius_mm * 1e-3 / mu, "dissipation_W": dp * q_si,
        "velocity_max_m_s": float(np.linalg.norm(vel, axis=1).max()),
        "velocity_mean_m_s": _volume_mean(mesh, np.linalg.norm(vel, axis=1)), "dofs": int(4 * len(mesh.points_mm)),
        "iterations": 1, "wall_time_s": 0.5, "model": "stokes", "viscosity_Pa_s": mu,
        "regime_note": "fixture: analytic lubrication flow, no inertia.",
        "density_kg_m3": rho, "inflow": {"flow_rate_mL_min": flow_ml_min},
        "provenance": provenance(parameters={"fixture": "lubrication", "viscosity_Pa_s": mu}),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2), encoding="utf-8")
    return summary


def write_surface(shape: Shape, path: Path) -> Path:
    points, faces = revolution_surface(shape)
    pv.PolyData(points, np.hstack([np.full((len(faces), 1), 3), faces]).ravel()).save(path)
    return path


@dataclass
class ReportCase:
    """Paths of a complete fixture patient (pre and post, and in `virtual_case` the virtual post with
    its pyeloplasty record) plus sweep summaries."""

    root: Path
    results: dict[str, Path] = field(default_factory=dict)
    meshes: dict[str, Path] = field(default_factory=dict)
    surfaces: dict[str, Path] = field(default_factory=dict)
    metrics: dict[str, Path] = field(default_factory=dict)
    sweeps: list[dict] = field(default_factory=list)   # {kind, stage, value, summary}
    summaries: dict[str, dict] = field(default_factory=dict)
    pyeloplasty: Path | None = None


def _sweep_summary(base: dict, path: Path, **changes) -> Path:
    record = json.loads(json.dumps(base))
    record.update(changes)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record), encoding="utf-8")
    return path


def build_case(root: Path) -> ReportCase:
    """Write the full fixture patient under `root`."""
    case = ReportCase(root=root)
    for stage, shape in (("pre", PRE), ("post", POST)):
        _build_stage(case, root, stage, shape)
    return case


def _build_stage(case: ReportCase, root: Path, stage: str, shape: Shape, mesh_edges=MESH_EDGES_MM) -> None:
    """One stage's mesh, results, surface, metrics and sweep summaries, recorded in `case`."""
    mesh = tagged_mesh(shape)
    mesh_dir = write_mesh_dir(mesh, root / stage / "mesh")
    (mesh_dir / "mesh_report.json").write_text(json.dumps(
        {"counts": {"tetrahedra": int(len(mesh.tets)), "points": int(len(mesh.points_mm))}}), encoding="utf-8")
    res = root / stage / "results"
    summary = write_results(shape, mesh, res)
    case.results[stage], case.meshes[stage], case.summaries[stage] = res, mesh_dir, summary
    case.surfaces[stage] = write_surface(shape, root / stage / "surface.vtp")
    # the record of `kidmesh evaluate` (kidmesh/metrics.py), abridged
    metrics = {"assd_mesh": 0.41 if stage == "pre" else 0.37, "hd95_mesh": 1.2, "hd_mesh": 2.3, "dice": 0.93,
               "jaccard": 0.87, "fraction_vertices_beyond_3.2mm": 0.015, "watertight": True,
               "validity": {"genus": 0, "n_components": 1}, "seconds": 12.5}
    case.metrics[stage] = root / stage / "metrics.json"
    case.metrics[stage].write_text(json.dumps(metrics), encoding="utf-8")
    sweep_dir = root / stage / "sweeps"
    dp = summary["pressure_drop_Pa"]
    for mu in (0.0018, 0.0022):  # Stokes: pressure and WSS scale with mu, velocity unchanged
        k = mu / 0.002
        p = _sweep_summary(summary, sweep_dir / f"mu{mu}.json", viscosity_Pa_s=mu,
                           pressure_drop_Pa=dp * k, pressure_drop_cmH2O=dp * k / CMH2O,
                           wss_mean_Pa=summary["wss_mean_Pa"] * k, wss_p99_Pa=summary["wss_p99_Pa"] * k)
        case.sweeps.append({"kind": "viscosity", "stage": stage, "value": mu, "summary": str(p)})
    for q in (5.0, 10.0):  # a small inertial loss on top of the viscous resistance
        scale = q + 0.02 * q * q
        faces = {n: dict(f, flow_mL_min=f["flow_mL_min"] * q) for n, f in summary["faces"].items()}
        p = _sweep_summary(summary, sweep_dir / f"q{q}.json", faces=faces, pressure_drop_Pa=dp * scale,
                           pressure_drop_cmH2O=dp * scale / CMH2O)
        case.sweeps.append({"kind": "flow", "stage": stage, "value": q, "summary": str(p)})
    for h in mesh_edges:  # second-order discretisation error: dp_h = dp (1 + 0.05 h^2)
        p = _sweep_summary(summary, sweep_dir / f"h{h}.json", pressure_drop_Pa=dp * (1 + 0.05 * h * h))
        case.sweeps.append({"kind": "mesh", "stage": stage, "value": h, "summary": str(p)})


# the record of `kidmesh pyeloplasty --json` for VIRTUAL on PRE (cfd/pyeloplasty/operation.py), abridged
PYELOPLASTY_RECORD = {
    "narrowing_before": {"radius_mm": PRE.upj_radius, "length_mm": 6.5, "ureter_radius_mm": VIRTUAL.upj_radius,
                         "pelvis_radius_mm": PRE.pelvis_radius, "centre_mm": [0.0, 0.0, 10.0]},
    "target_radius_mm": VIRTUAL.upj_radius, "target_from": "the ureter below the narrowing",
    "funnel_length_mm": 4.8, "anastomosis_length_mm": 7.5, "narrowest_radius_after_mm": 1.55,
    "reduce_pelvis_fraction": 0.0, "pelvis_reduction_mm": 0.0, "volume_before_mL": 9.87, "volume_after_mL": 9.91}


@functools.lru_cache(maxsize=1)
def virtual_case() -> ReportCase:
    """The shared fixture patient with a virtual post (VIRTUAL, sweeps on one mesh as the workflow
    runs them) and its pyeloplasty record; one per test process."""
    base = shared_case()
    case = ReportCase(root=base.root, results=dict(base.results), meshes=dict(base.meshes),
                      surfaces=dict(base.surfaces), metrics=dict(base.metrics), sweeps=list(base.sweeps),
                      summaries=dict(base.summaries))
    _build_stage(case, base.root, "virtual", VIRTUAL, mesh_edges=MESH_EDGES_MM[:1])
    del case.metrics["virtual"]                # no truth for a computed operation
    case.pyeloplasty = base.root / "virtual" / "pyeloplasty.json"
    case.pyeloplasty.write_text(json.dumps(PYELOPLASTY_RECORD), encoding="utf-8")
    return case


@functools.lru_cache(maxsize=1)
def shared_case() -> ReportCase:
    """One fixture patient per test process (read-only for the tests)."""
    root = Path(tempfile.mkdtemp(prefix="kidmesh-report-fixture-"))
    atexit.register(shutil.rmtree, root, True)
    return build_case(root)


def cli_arguments(case: ReportCase, out_html: Path, patient: str = "P001") -> list[str]:
    """`kidmesh report` arguments for the whole fixture patient with every sweep."""
    args = ["report", "--patient", patient, "-o", str(out_html)]
    for stage in [s for s in ("pre", "virtual", "post") if s in case.results]:
        args += [f"--{stage}-results", str(case.results[stage]), f"--{stage}-mesh", str(case.meshes[stage]),
                 f"--{stage}-surface", str(case.surfaces[stage])]
        args += [f"--{stage}-metrics", str(case.metrics[stage])] if stage in case.metrics else []
    args += ["--virtual-pyeloplasty", str(case.pyeloplasty)] if case.pyeloplasty else []
    for e in case.sweeps:
        args += ["--sweep", f"kind={e['kind']},stage={e['stage']},value={e['value']},summary={e['summary']}"]
    return args


@functools.lru_cache(maxsize=1)
def shared_report() -> Path:
    """The fixture patient's report, written once per test process through the CLI."""
    case = shared_case()
    out = case.root / "report" / "P001.html"
    code = main(cli_arguments(case, out))
    if code != 0:
        raise RuntimeError(f"kidmesh report failed with exit code {code}")
    return out
