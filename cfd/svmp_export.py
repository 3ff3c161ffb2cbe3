"""An svMultiPhysics case beside a mesh directory: `solver.xml` and its inflow files, so that a
modeller can run our case (the same mesh, fluid, inflow and outlets) in svMultiPhysics.

    write_svmp_case(mesh, MESHDIR, SvmpCase(viscosity_Pa_s=0.002, inflow=Inflow.from_user(1.0, None)))

The mesh directory already follows svMultiPhysics' layout (1-based GlobalNodeID and
GlobalElementID, one file per face); this adds

    MESHDIR/solver.xml                     the fluid equation, run from MESHDIR
    MESHDIR/svmp-inflow/<inlet>.flow       pulsatile inflow: time (s) and flow (mm^3/s) per inlet
    MESHDIR/svmp-inflow/<inlet>.profile    our inflow profile per node (node index, value)

Units: the mesh is in mm, so the case is written in mm, g, s: density g/mm^3 (kg/m^3 x 1e-6),
viscosity g/(mm s) (the number in Pa.s), pressure g/(mm s^2) (the number in Pa), flow mm^3/s
(mL/min x 1000/60), velocity mm/s, resistance g/(mm^4 s) (Pa.s/mL x 1e-3). Inflow as ours: the
total flow split over the inlets by area, imposed as a flux (negative: into the domain) with
either our profile (the Poisson solution on each cap, `cfd.boundary_conditions.inlet_profile`,
at the cap's nodes, svMultiPhysics' 'User_defined' profile) or svMultiPhysics' own 'Parabolic';
a uniform inlet velocity is a 'Flat' profile. Outlets: zero pressure (Neumann 0) or a
resistance, p = R Q. Walls: no slip. Steady inflow marches in time to the steady state: 40 steps
of a quarter of the viscous time rho R^2 / mu of the widest cap; a pulsatile waveform runs
`cycles` periods of `steps_per_cycle` steps and saves the last one.

The profile file holds one line per face node, `index value`, the index 0-based (GlobalNodeID - 1),
as svMultiPhysics' reader (read_files.cpp, read_spatial_values) looks nodes up.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cfd.boundary_conditions import ML_MIN_TO_M3_S, Inflow, checked_outlet_resistance, inlet_profile
from cfd.fem.space import P2P1Space
from cfd.meshdir import SURFACES_DIR, VOLUME_FILE, TaggedMesh
from foundation.atomic import write_text_atomic
from foundation.errors import InputError
from foundation.values import positive_finite

SOLVER_FILE = "solver.xml"
INFLOW_DIR = "svmp-inflow"
PROFILES = ("poisson", "parabolic")
ML_MIN_TO_MM3_S = 1000.0 / 60.0
STEADY_STEPS = 40
STEADY_STEP_VISCOUS_TIMES = 0.25


@dataclass(frozen=True)
class SvmpCase:
    """The physics of the case; SI and clinical units as `kidmesh solve` takes them.

    inflow: `Inflow` (total flow rate m^3/s or uniform velocity m/s); outlet_resistance_Pa_s_per_mL:
    None for zero-pressure outlets; profile: 'poisson' (ours, per node) or 'parabolic'
    (svMultiPhysics'); waveform: ((t s, total inflow mL/min), ...) over one period for a
    pulsatile case (None: steady at `inflow`)."""

    viscosity_Pa_s: float = 0.002
    density_kg_m3: float = 1050.0
    inflow: Inflow = Inflow("flow_rate", 1.0 * ML_MIN_TO_M3_S)
    outlet_resistance_Pa_s_per_mL: float | None = None
    profile: str = "poisson"
    waveform: tuple[tuple[float, float], ...] | None = None
    cycles: int = 3
    steps_per_cycle: int = 100

    def __post_init__(self) -> None:
        positive_finite(self.viscosity_Pa_s, "viscosity (Pa.s)")
        positive_finite(self.density_kg_m3, "density (kg/m^3)")
        if self.outlet_resistance_Pa_s_per_mL is not None:
            checked_outlet_resistance(self.outlet_resistance_Pa_s_per_mL)
        if self.profile not in PROFILES:
            raise InputError(f"the svMultiPhysics inflow profile must be one of {', '.join(PROFILES)}, "
                             f"got {self.profile!r}")
        if self.waveform is not None and self.inflow.kind != "flow_rate":
            raise InputError("a pulsatile waveform is a flow rate; it cannot go with a uniform inlet velocity")
        if not (isinstance(self.cycles, int) and 1 <= self.cycles <= 100):
            raise InputError(f"the number of cycles must be an integer 1-100, got {self.cycles!r}")
        if not (isinstance(self.steps_per_cycle, int) and 10 <= self.steps_per_cycle <= 100_000):
            raise InputError(f"the steps per cycle must be an integer 10-100000, got {self.steps_per_cycle!r}")


def read_waveform(path: str | Path) -> tuple[tuple[float, float], ...]:
    """One period of a pulsatile inflow from a text file of two columns, time (s) and total inflow
    (mL/min), separated by spaces, tabs or a comma; '#' starts a comment. InputError naming the file
    for fewer than two rows, times that do not increase, non-finite values or no flow at all."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as err:
        raise InputError(f"cannot read the waveform ({err})", path) from None
    rows = []
    for number, line in enumerate(lines, start=1):
        text = line.split("#", 1)[0].replace(",", " ").split()
        if not text:
            continue
        try:
            t, q = (float(v) for v in text) if len(text) == 2 else (math.nan, math.nan)
        except ValueError:
            t, q = math.nan, math.nan
        if not (math.isfinite(t) and math.isfinite(q)):
            raise InputError(f"line {number}: expected two finite numbers, time (s) and inflow (mL/min), "
                             f"found {line.strip()!r}", path)
        rows.append((t, q))
    if len(rows) < 2:
        raise InputError("a waveform needs at least two rows (time s, inflow mL/min)", path)
    if any(b[0] <= a[0] for a, b in zip(rows, rows[1:])):
        raise InputError("the waveform's times must increase from row to row", path)
    if not any(q != 0 for _, q in rows):
        raise InputError("the waveform carries no flow (every inflow is 0)", path)
    return tuple(rows)


def _inlet_shares(mesh: TaggedMesh) -> dict[str, float]:
    """Each inlet's share of the total inflow: its area over the inlets' (as `build_dirichlet`)."""
    areas = {}
    for face in mesh.faces_with_role("inlet"):
        x = mesh.points_mm[mesh.triangles_of(face.id)]
        areas[face.name] = 0.5 * float(np.linalg.norm(np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), axis=1).sum())
    total = sum(areas.values())
    return {name: area / total for name, area in areas.items()}


def node_profiles(mesh: TaggedMesh) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per inlet: (0-based node indices of its face (k,), our inflow speed shape there (k,), peak 1,
    0 at the rim): the vertex values of the P2 Poisson profile that `kidmesh solve` imposes."""
    space = P2P1Space(mesh.points_mm * 1e-3, mesh.tets)
    walls = [f.id for f in mesh.faces_with_role("wall")]
    wall_dofs = np.unique(space.face_p2(mesh.boundary_faces[np.isin(mesh.boundary_face_ids, walls)]))
    out = {}
    for face in mesh.faces_with_role("inlet"):
        triangles = mesh.triangles_of(face.id)
        dofs, values, _, normal, _ = inlet_profile(space, triangles, Inflow("flow_rate", 1.0), 1.0, face.name,
                                                   wall_dofs)
        speed = dict(zip(dofs.tolist(), (-values @ normal).tolist()))
        nodes = np.unique(triangles)
        shape = np.array([max(speed.get(int(n), 0.0), 0.0) for n in nodes])
        out[face.name] = (nodes, shape / max(float(shape.max()), 1e-300))      # peak 1: only the shape counts
    return out


def _text(parent: ET.Element, tag: str, value: object, **attributes: str) -> ET.Element:
    element = ET.SubElement(parent, tag, attributes)
    element.text = f" {value} "
    return element


def _time_stepping(mesh: TaggedMesh, case: SvmpCase) -> tuple[int, float, int, int]:
    """(steps, step size s, first saved step, saving increment)."""
    if case.waveform is None:
        radius_m = max(f.radius_mm for f in mesh.faces if f.role != "wall") * 1e-3
        step = STEADY_STEP_VISCOUS_TIMES * case.density_kg_m3 * radius_m ** 2 / case.viscosity_Pa_s
        return STEADY_STEPS, step, STEADY_STEPS, STEADY_STEPS
    period = case.waveform[-1][0] - case.waveform[0][0]
    steps = case.cycles * case.steps_per_cycle
    return steps, period / case.steps_per_cycle, steps - case.steps_per_cycle + 1, max(1, case.steps_per_cycle // 20)


def _general(root: ET.Element, mesh: TaggedMesh, case: SvmpCase) -> None:
    steps, step, first_saved, increment = _time_stepping(mesh, case)
    general = ET.SubElement(root, "GeneralSimulationParameters")
    for tag, value in (("Continue_previous_simulation", "false"), ("Number_of_spatial_dimensions", 3),
                       ("Number_of_time_steps", steps), ("Time_step_size", f"{step:.6g}"),
                       ("Spectral_radius_of_infinite_time_step", 0.5), ("Searched_file_name_to_trigger_stop", "STOP_SIM"),
                       ("Save_results_to_VTK_format", "true"), ("Name_prefix_of_saved_VTK_files", "result"),
                       ("Increment_in_saving_VTK_files", increment), ("Start_saving_after_time_step", first_saved),
                       ("Increment_in_saving_restart_files", steps), ("Convert_BIN_to_VTK_format", 0),
                       ("Verbose", 1), ("Warning", 0), ("Debug", 0)):
        _text(general, tag, value)
    add_mesh = ET.SubElement(root, "Add_mesh", {"name": "msh"})
    _text(add_mesh, "Mesh_file_path", VOLUME_FILE)
    for face in mesh.faces:
        add_face = ET.SubElement(add_mesh, "Add_face", {"name": face.name})
        _text(add_face, "Face_file_path", f"{SURFACES_DIR}/{face.name}.vtp")


def _equation(root: ET.Element, case: SvmpCase) -> ET.Element:
    equation = ET.SubElement(root, "Add_equation", {"type": "fluid"})
    for tag, value in (("Coupled", "true"), ("Min_iterations", 3), ("Max_iterations", 10), ("Tolerance", "1e-11"),
                       ("Backflow_stabilization_coefficient", 0.2),
                       ("Density", f"{case.density_kg_m3 * 1e-6:.6g}")):
        _text(equation, tag, value)
    viscosity = ET.SubElement(equation, "Viscosity", {"model": "Constant"})
    _text(viscosity, "Value", f"{case.viscosity_Pa_s:.6g}")
    output = ET.SubElement(equation, "Output", {"type": "Spatial"})
    for tag in ("Velocity", "Pressure", "Traction", "WSS"):
        _text(output, tag, "true")
    solver = ET.SubElement(equation, "LS", {"type": "NS"})
    algebra = ET.SubElement(solver, "Linear_algebra", {"type": "fsils"})
    _text(algebra, "Preconditioner", "fsils")
    for tag, value in (("Max_iterations", 15), ("NS_GM_max_iterations", 10), ("NS_CG_max_iterations", 300),
                       ("Tolerance", "1e-3"), ("NS_GM_tolerance", "1e-3"), ("NS_CG_tolerance", "1e-3"),
                       ("Absolute_tolerance", "1e-17"), ("Krylov_space_dimension", 250)):
        _text(solver, tag, value)
    return equation


def _inlet_bc(equation: ET.Element, name: str, share: float, case: SvmpCase, files: dict[str, str]) -> None:
    bc = ET.SubElement(equation, "Add_BC", {"name": name})
    _text(bc, "Type", "Dir")
    if case.inflow.kind == "velocity":           # a plug of the given speed, into the domain
        _text(bc, "Time_dependence", "Steady")
        _text(bc, "Value", f"{-case.inflow.value * 1e3:.9g}")
        _text(bc, "Profile", "Flat")
        return
    if case.waveform is None:
        _text(bc, "Time_dependence", "Steady")
        _text(bc, "Value", f"{-share * case.inflow.value / ML_MIN_TO_M3_S * ML_MIN_TO_MM3_S:.9g}")
    else:
        flow = f"{INFLOW_DIR}/{name}.flow"
        rows = [(t - case.waveform[0][0], -share * q * ML_MIN_TO_MM3_S) for t, q in case.waveform]
        modes = max(1, min(16, len(rows) // 2))
        files[flow] = f"{len(rows)} {modes}\n" + "".join(f"{t:.9g} {q:.9g}\n" for t, q in rows)
        _text(bc, "Time_dependence", "Unsteady")
        _text(bc, "Temporal_values_file_path", flow)
    if case.profile == "poisson":
        _text(bc, "Profile", "User_defined")
        _text(bc, "Spatial_profile_file_path", f"{INFLOW_DIR}/{name}.profile")
    else:
        _text(bc, "Profile", "Parabolic")
    _text(bc, "Impose_flux", "true")


def svmp_case_files(mesh: TaggedMesh, case: SvmpCase) -> dict[str, str]:
    """{path relative to MESHDIR: text} of the case: solver.xml and its inflow files."""
    if not mesh.faces_with_role("inlet") or not mesh.faces_with_role("outlet"):
        raise InputError("an svMultiPhysics case needs at least one inlet and one outlet face")
    root = ET.Element("svMultiPhysicsFile", {"version": "0.1"})
    root.append(ET.Comment(" Written by kidmesh mesh (export svmp). Units mm, g, s: density g/mm^3, viscosity "
                           "g/(mm s) = Pa.s, pressure g/(mm s^2) = Pa, flow mm^3/s (negative into the domain). "
                           "Run from this folder: svmultiphysics solver.xml "))
    _general(root, mesh, case)
    equation = _equation(root, case)
    files: dict[str, str] = {}
    for name, share in _inlet_shares(mesh).items():
        _inlet_bc(equation, name, share, case, files)
    if case.inflow.kind == "flow_rate" and case.profile == "poisson":
        for name, (nodes, shape) in node_profiles(mesh).items():
            files[f"{INFLOW_DIR}/{name}.profile"] = "".join(f"{n} {v:.9g}\n" for n, v in zip(nodes, shape))
    resistance = case.outlet_resistance_Pa_s_per_mL
    for face in mesh.faces:
        if face.role == "inlet":
            continue
        bc = ET.SubElement(equation, "Add_BC", {"name": face.name})
        if face.role == "wall":
            for tag, value in (("Type", "Dir"), ("Time_dependence", "Steady"), ("Value", "0.0")):
                _text(bc, tag, value)
        elif resistance:
            for tag, value in (("Type", "Neu"), ("Time_dependence", "Resistance"), ("Value", f"{resistance * 1e-3:.9g}")):
                _text(bc, tag, value)
        else:
            for tag, value in (("Type", "Neu"), ("Time_dependence", "Steady"), ("Value", "0.0")):
                _text(bc, tag, value)
    ET.indent(root, space="  ")
    files[SOLVER_FILE] = '<?xml version="1.0" encoding="UTF-8" ?>\n' + ET.tostring(root, encoding="unicode") + "\n"
    return files


def write_svmp_case(mesh: TaggedMesh, out_dir: str | Path, case: SvmpCase | None = None) -> list[Path]:
    """Write the case's files into `out_dir` (each atomically); returns their paths, solver.xml first."""
    out_dir = Path(out_dir)
    files = svmp_case_files(mesh, case or SvmpCase())
    written = []
    for relative in sorted(files, key=lambda name: name != SOLVER_FILE):
        path = out_dir / relative
        write_text_atomic(path, files[relative])
        written.append(path)
    return written
