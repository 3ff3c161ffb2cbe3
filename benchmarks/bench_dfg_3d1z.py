"""DFG 3D-1Z (Schaefer and Turek 1996): steady Navier-Stokes at Re 20 around a cylinder across a
square channel, solved by `kidmesh solve` with the benchmark's inflow given per inlet node.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_dfg_3d1z.py --out /tmp/dfg \
        [--h-cylinder 0.008] [--h-far 0.04] [--layers 12] [--stokes]

The case (lengths in m here; the mesh directory is written in mm, as `kidmesh solve` reads it):
channel [0, 2.5] x [0, 0.41] x [0, 0.41], a cylinder of diameter D = 0.1 along z through the
whole height, centred at (0.5, 0.2); kinematic viscosity 1e-3 m^2/s, density 1 kg/m^3 (so
--viscosity 1e-3 --density 1); no-slip on the four channel walls and the cylinder; do-nothing
outflow at x = 2.5 (the natural condition of the Laplace form of the viscous term, which is the
benchmark's); inflow U(0, y, z) = 16 U_m y z (H - y)(H - z) / H^4 with U_m = 0.45 m/s, written to
a file (`kidmesh solve --inflow-profile`, speeds as given). The mean inflow speed is
U_bar = 4 U_m / 9 = 0.2 m/s, so Re = U_bar D / nu = 20.

Reported against the 1996 intervals: dp = p(0.45, 0.2, 0.205) - p(0.55, 0.2, 0.205) in
[0.165, 0.175] Pa (both points are mesh vertices, so dp is read off the P1 pressure), and the drag
and lift coefficients c = 2 F / (rho U_bar^2 D H) in [6.05, 6.25] and [0.008, 0.010]. The forces
are the residual of the discrete momentum equation tested with the velocity basis functions of
the cylinder's dofs (the volume-integral form of the force, John 2004), from the P2 field in
result_p2.vtu.

The mesh: a triangulation of the channel's cross-section z = const (force-balanced point
smoothing in the manner of Persson and Strang's distmesh, sizes from --h-cylinder on the cylinder
growing by --growth per unit distance up to --h-far), extruded through --layers layers of
prisms, denser at z = 0 and z = H and with a level at z = H/2, each prism cut into three
tetrahedra along diagonals chosen by vertex number so that neighbours match. With --stokes the
Stokes solve of the same case runs too, to give the Navier-Stokes/Stokes time ratio.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyvista as pv
import scipy.spatial

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from cfd.fem import assembly as asm  # noqa: E402
from cfd.fem.space import P2P1Space  # noqa: E402
from cfd.meshdir import FaceInfo, TaggedMesh, boundary_faces_of_tets, write_mesh_dir  # noqa: E402
from foundation.geometry import orient_tets_positive  # noqa: E402

LENGTH, HEIGHT, DIAMETER = 2.5, 0.41, 0.1
CENTRE = np.array([0.5, 0.2])
U_MAX, NU, RHO = 0.45, 1e-3, 1.0
U_MEAN = 4.0 * U_MAX / 9.0
POINT_FRONT, POINT_BACK = (0.45, 0.2, 0.205), (0.55, 0.2, 0.205)
INTERVALS = {"dp_Pa": (0.165, 0.175), "drag": (6.05, 6.25), "lift": (0.008, 0.010)}
MM = 1e3


# ---------------------------------------------------------------- the cross-section
def section_distance(p: np.ndarray) -> np.ndarray:
    """(n,) signed distance to the cross-section's boundary, negative inside (m)."""
    x, y = p[:, 0], p[:, 1]
    box = -np.minimum.reduce([x, LENGTH - x, y, HEIGHT - y])
    hole = 0.5 * DIAMETER - np.linalg.norm(p - CENTRE, axis=1)
    return np.maximum(box, hole)


def section_size(p: np.ndarray, h_cyl: float, h_far: float, growth: float) -> np.ndarray:
    """(n,) target edge length (m): h_cyl on the cylinder, growing linearly with distance."""
    dist = np.maximum(np.linalg.norm(p - CENTRE, axis=1) - 0.5 * DIAMETER, 0.0)
    return np.minimum(h_far, h_cyl + growth * dist)


def _boundary_points(h_cyl: float, h_far: float, growth: float) -> np.ndarray:
    """Fixed nodes: the cylinder at spacing h_cyl with nodes at its front and back, the
    rectangle's sides at the local size, and the corners."""
    n_circle = 2 * int(np.ceil(np.pi * DIAMETER / h_cyl / 2))
    t = np.linspace(0, 2 * np.pi, n_circle, endpoint=False)          # t = 0 and pi are nodes
    circle = CENTRE + 0.5 * DIAMETER * np.stack([np.cos(t), np.sin(t)], axis=1)
    sides = []
    for a, b in (((0, 0), (LENGTH, 0)), ((LENGTH, 0), (LENGTH, HEIGHT)), ((LENGTH, HEIGHT), (0, HEIGHT)),
                 ((0, HEIGHT), (0, 0))):
        a, b = np.array(a, float), np.array(b, float)
        s = [0.0]                                                    # arc length, stepping by the local size
        total = np.linalg.norm(b - a)
        while s[-1] < total:
            s.append(s[-1] + section_size((a + (b - a) * s[-1] / total)[None], h_cyl, h_far, growth)[0])
        s = np.array(s) * total / s[-1]                              # stretch to end at the corner
        sides.append(a + (b - a) * (s[:-1, None] / total))
    return np.vstack([circle, *sides])


def section_mesh(h_cyl: float, h_far: float, growth: float, iterations: int = 80,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, 2) m, triangles (K, 3)) of the cross-section; boundary nodes come first."""
    rng = np.random.default_rng(seed)
    fixed = _boundary_points(h_cyl, h_far, growth)
    step = 0.8 * h_cyl
    gx, gy = np.meshgrid(np.arange(0, LENGTH, step), np.arange(0, HEIGHT, step * np.sqrt(3) / 2))
    gx[1::2] += step / 2
    cand = np.stack([gx.ravel(), gy.ravel()], axis=1)
    size = section_size(cand, h_cyl, h_far, growth)
    inside = section_distance(cand) < -0.5 * size
    keep = inside & (rng.random(len(cand)) < (step / size) ** 2)
    free = cand[keep]
    for _ in range(iterations):
        pts = np.vstack([fixed, free])
        tri = _triangulate(pts)
        edges = np.unique(np.sort(tri[:, [[0, 1], [1, 2], [2, 0]]].reshape(-1, 2), axis=1), axis=0)
        vec = pts[edges[:, 0]] - pts[edges[:, 1]]
        length = np.linalg.norm(vec, axis=1)
        want = section_size(0.5 * (pts[edges[:, 0]] + pts[edges[:, 1]]), h_cyl, h_far, growth)
        want *= 1.2 * np.sqrt((length ** 2).sum() / (want ** 2).sum())   # bars push: a slightly long rest length
        force = np.maximum(want - length, 0.0) / length
        move = np.zeros_like(pts)
        np.add.at(move, edges[:, 0], force[:, None] * vec)
        np.add.at(move, edges[:, 1], -force[:, None] * vec)
        free = free + 0.2 * move[len(fixed):]
        free = _keep_inside(free, h_cyl, h_far, growth)
    pts = np.vstack([fixed, free])
    return pts, _triangulate(pts)


def _keep_inside(free: np.ndarray, h_cyl: float, h_far: float, growth: float) -> np.ndarray:
    """Free nodes pushed back to a quarter of the local size inside the boundary."""
    margin = 0.25 * section_size(free, h_cyl, h_far, growth)
    d = section_distance(free)
    out = d > -margin
    if out.any():
        eps = 1e-7
        p = free[out]
        grad = np.stack([(section_distance(p + [eps, 0]) - d[out]) / eps,
                         (section_distance(p + [0, eps]) - d[out]) / eps], axis=1)
        free[out] = p - (d[out] + margin[out])[:, None] * grad
    return free


def _triangulate(pts: np.ndarray) -> np.ndarray:
    tri = scipy.spatial.Delaunay(pts).simplices
    centroids = pts[tri].mean(axis=1)
    return tri[section_distance(centroids) < -1e-9]


def min_angle_deg(pts: np.ndarray, tri: np.ndarray) -> float:
    x = pts[tri]
    angles = []
    for i in range(3):
        a, b = x[:, (i + 1) % 3] - x[:, i], x[:, (i + 2) % 3] - x[:, i]
        cos = (a * b).sum(1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    return float(np.min(angles))


# ---------------------------------------------------------------- the channel
def z_levels(layers: int) -> np.ndarray:
    """(layers + 1,) levels in [0, H]: half uniform, half cosine (denser at the walls); H/2 is one."""
    if layers % 2:
        raise SystemExit("--layers must be even, so that z = H/2 (the pressure points) is a level")
    s = np.arange(layers + 1) / layers
    return HEIGHT * (0.5 * s + 0.25 * (1 - np.cos(np.pi * s)))


def extrude(pts2: np.ndarray, tri: np.ndarray, levels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(points (n, 3) m, tets (M, 4)) of the prisms over `tri` between `levels`, three tets each."""
    n2 = len(pts2)
    points = np.vstack([np.column_stack([pts2, np.full(n2, z)]) for z in levels])
    a, b, c = np.sort(tri, axis=1).T               # diagonals leave each quad from its lowest vertex
    tets = []
    for k in range(len(levels) - 1):
        lo, hi = k * n2, (k + 1) * n2
        tets += [np.stack([a + lo, b + lo, c + lo, c + hi], axis=1),
                 np.stack([a + lo, b + lo, b + hi, c + hi], axis=1),
                 np.stack([a + lo, a + hi, b + hi, c + hi], axis=1)]
    tets, _ = orient_tets_positive(points, np.vstack(tets))
    return points, tets


def _face(name: str, face_id: int, role: str, points_mm: np.ndarray, tris: np.ndarray) -> FaceInfo:
    x = points_mm[tris]
    cross = np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0])
    areas = 0.5 * np.linalg.norm(cross, axis=1)
    centroid = (x.mean(axis=1) * areas[:, None]).sum(axis=0) / areas.sum()
    normal = np.zeros(3) if role == "wall" else cross.sum(axis=0) / np.linalg.norm(cross.sum(axis=0))
    radius = 0.0 if role == "wall" else float(np.sqrt(areas.sum() / np.pi))
    return FaceInfo(name, face_id, role, float(areas.sum()), centroid.tolist(), normal.tolist(), radius)


def channel_mesh(points: np.ndarray, tets: np.ndarray) -> TaggedMesh:
    """The tagged mesh (mm): faces inlet (x = 0), outlet (x = L), cylinder and walls (roles wall)."""
    faces, owners = boundary_faces_of_tets(tets, points)
    centre = points[faces].mean(axis=1)
    ids = np.full(len(faces), 1)                                     # channel walls
    ids[np.linalg.norm(centre[:, :2] - CENTRE, axis=1) < 0.5 * DIAMETER + 1e-6] = 4
    ids[centre[:, 0] < 1e-9] = 2
    ids[centre[:, 0] > LENGTH - 1e-9] = 3
    pmm = points * MM
    infos = [_face(name, i, role, pmm, faces[ids == i])
             for name, i, role in (("walls", 1, "wall"), ("inlet", 2, "inlet"), ("outlet", 3, "outlet"),
                                   ("cylinder", 4, "wall"))]
    return TaggedMesh(pmm, tets, faces, ids, owners, infos, {"generator": "benchmarks/bench_dfg_3d1z.py"})


def inflow_speeds(points: np.ndarray) -> np.ndarray:
    """(n,) the benchmark's inflow 16 U_m y z (H - y)(H - z) / H^4 (m/s) at points (n, 3) m."""
    y, z = points[:, 1], points[:, 2]
    return 16 * U_MAX * y * z * (HEIGHT - y) * (HEIGHT - z) / HEIGHT ** 4


# ---------------------------------------------------------------- evaluation
def forces(mesh: TaggedMesh, result_dir: Path) -> tuple[float, float, dict]:
    """(drag N, lift N, the field's check): the momentum residual on the cylinder's dofs."""
    space = P2P1Space(mesh.points_mm / MM, mesh.tets)
    grid = pv.read(result_dir / "result_p2.vtu")
    if np.abs(np.asarray(grid.points) / MM - space.p2_coords).max() > 1e-9:
        raise SystemExit("result_p2.vtu does not hold the P2 nodes in the solver's order")
    u = np.asarray(grid.point_data["Velocity"], dtype=np.float64)
    p = np.asarray(grid.point_data["Pressure"], dtype=np.float64)[:space.n_vertices]
    n2 = space.n_p2
    conv = asm.convection_matrix(space, u, RHO)
    blocked = u.T.ravel()
    mom = asm.viscous_matrix(space, NU * RHO) @ blocked + asm.divergence_matrix(space).T @ p
    mom += np.concatenate([conv @ u[:, a] for a in range(3)])
    dofs = np.unique(space.face_p2(mesh.triangles_of(mesh.face("cylinder").id)))
    interior = np.setdiff1d(np.arange(n2), np.unique(space.face_p2(mesh.boundary_faces)))
    check = {"interior_momentum_residual_rel": float(np.abs(mom[interior]).max() / np.abs(mom).max())}
    return -float(mom[dofs].sum()), -float(mom[n2 + dofs].sum()), check


def vertex_at(points: np.ndarray, target) -> int:
    i = int(np.argmin(np.linalg.norm(points - np.asarray(target), axis=1)))
    if np.linalg.norm(points[i] - target) > 1e-9:
        raise SystemExit(f"no mesh vertex at {target}")
    return i


def solve(mesh_dir: Path, profile: Path, out: Path, model: str) -> tuple[dict, float]:
    cmd = [sys.executable, "-m", "kidmesh", "solve", "-m", str(mesh_dir), "-o", str(out), "--model", model,
           "--viscosity", str(NU * RHO), "--density", str(RHO), "--inflow-profile", str(profile)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, cwd=ROOT)
    return json.loads((out / "summary.json").read_text()), time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, required=True, help="working folder (mesh, profile, results)")
    ap.add_argument("--h-cylinder", type=float, default=0.008, help="edge length on the cylinder, m")
    ap.add_argument("--h-far", type=float, default=0.04, help="largest edge length in the section, m")
    ap.add_argument("--growth", type=float, default=0.25, help="edge length growth per m from the cylinder")
    ap.add_argument("--layers", type=int, default=12, help="prism layers across the height (even)")
    ap.add_argument("--stokes", action="store_true", help="also time the Stokes solve of the same case")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    pts2, tri = section_mesh(args.h_cylinder, args.h_far, args.growth)
    points, tets = extrude(pts2, tri, z_levels(args.layers))
    mesh = channel_mesh(points, tets)
    write_mesh_dir(mesh, args.out / "mesh")
    inlet_nodes = np.unique(mesh.triangles_of(mesh.face("inlet").id))
    profile = args.out / "inflow.profile"
    profile.write_text("".join(f"{i} {v:.15g}\n" for i, v in zip(inlet_nodes, inflow_speeds(points[inlet_nodes]))))
    mesh_s = time.perf_counter() - t0
    print(f"mesh: {len(tri)} section triangles (min angle {min_angle_deg(pts2, tri):.1f} deg), {args.layers} "
          f"layers, {len(tets)} tetrahedra, {len(points)} vertices ({mesh_s:.1f} s)", flush=True)

    summary, wall = solve(args.out / "mesh", profile, args.out / "navier-stokes", "navier-stokes")
    pressure = np.asarray(pv.read(args.out / "navier-stokes" / "result.vtu").point_data["Pressure"])
    dp = float(pressure[vertex_at(points, POINT_FRONT)] - pressure[vertex_at(points, POINT_BACK)])
    drag, lift, check = forces(mesh, args.out / "navier-stokes")
    scale = 2.0 / (RHO * U_MEAN ** 2 * DIAMETER * HEIGHT)
    figures = {"dp_Pa": dp, "drag": scale * drag, "lift": scale * lift}
    flow_exact = U_MEAN * HEIGHT ** 2
    record = {
        "tetrahedra": int(len(tets)), "dofs": summary["dofs"], "section_triangles": int(len(tri)),
        "layers": args.layers, "h_cylinder_m": args.h_cylinder, "h_far_m": args.h_far, "growth": args.growth,
        **figures, "inside_1996_intervals": {k: INTERVALS[k][0] <= v <= INTERVALS[k][1] for k, v in figures.items()},
        "inflow_imposed_over_exact": summary["inflow_prescribed_mL_min"] * 1e-6 / 60 / flow_exact,
        "mass_balance_error": summary["mass_balance_error"], "relative_residual": summary["relative_residual"],
        "krylov_iterations": summary["solver"].get("linear_iterations_total"),
        "nonlinear_steps": [f"{h['kind']} {h['linear_iterations']}" for h in summary["solver"]["history"]],
        "navier_stokes_wall_s": wall, "navier_stokes_solve_s": summary["timings_s"]["assembly_and_solve_s"],
        **check,
    }
    if args.stokes:
        stokes, stokes_wall = solve(args.out / "mesh", profile, args.out / "stokes", "stokes")
        record["stokes_solve_s"] = stokes["timings_s"]["assembly_and_solve_s"]
        record["navier_stokes_over_stokes"] = record["navier_stokes_solve_s"] / record["stokes_solve_s"]
    print(json.dumps(record, indent=1))


if __name__ == "__main__":
    main()
