"""`kidmesh mesh --export svmp`: an svMultiPhysics solver.xml beside the mesh, checked against the
element names of svMultiPhysics' own fluid examples, with our inflow (flow split by area, our
profile per node or theirs), zero-pressure or resistance outlets, steady or pulsatile."""
from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
import pyvista as pv

from cfd.boundary_conditions import Inflow
from cfd.meshdir import read_mesh_dir
from cfd.svmp_export import SOLVER_FILE, SvmpCase, read_waveform, svmp_case_files, write_svmp_case
from foundation.errors import InputError
from kidmesh.cli import main
from kidmesh.cli.solve import DEFAULT_FLOW_ML_MIN

# The element names of svMultiPhysics' fluid examples (SimVascular/svMultiPhysics,
# tests/cases/fluid/pipe_RCR_3d/solver.xml and tests/cases/fluid/iliac_artery/solver.xml).
FLUID_EXAMPLE_ELEMENTS = {
    "svMultiPhysicsFile", "GeneralSimulationParameters", "Continue_previous_simulation",
    "Number_of_spatial_dimensions", "Number_of_time_steps", "Time_step_size",
    "Spectral_radius_of_infinite_time_step", "Searched_file_name_to_trigger_stop", "Save_results_to_VTK_format",
    "Name_prefix_of_saved_VTK_files", "Increment_in_saving_VTK_files", "Start_saving_after_time_step",
    "Increment_in_saving_restart_files", "Convert_BIN_to_VTK_format", "Verbose", "Warning", "Debug",
    "Add_mesh", "Mesh_file_path", "Add_face", "Face_file_path", "Add_equation", "Coupled", "Min_iterations",
    "Max_iterations", "Tolerance", "Backflow_stabilization_coefficient", "Density", "Viscosity", "Value",
    "Output", "Velocity", "Pressure", "Traction", "Vorticity", "Divergence", "WSS", "LS", "Linear_algebra",
    "Preconditioner", "NS_GM_max_iterations", "NS_CG_max_iterations", "NS_GM_tolerance", "NS_CG_tolerance",
    "Absolute_tolerance", "Krylov_space_dimension", "Add_BC", "Type", "Time_dependence",
    "Temporal_values_file_path", "Profile", "Impose_flux", "RCR_values", "Capacitance", "Distal_resistance",
    "Proximal_resistance", "Distal_pressure", "Initial_pressure"}
# The one boundary-condition element our per-node profile needs beyond them, as svMultiPhysics'
# BoundaryConditionParameters declares it (Code/Source/solver/Parameters.cpp), with the profile
# names its reader accepts (read_files.cpp: Flat, Parabolic, User_defined).
BC_PARAMETER_ELEMENTS = {"Spatial_profile_file_path"}
PROFILE_NAMES = {"Flat", "Parabolic", "User_defined"}
ELEMENTS_WE_USE = {"svMultiPhysicsFile", "GeneralSimulationParameters", "Number_of_time_steps", "Time_step_size",
                   "Add_mesh", "Mesh_file_path", "Add_face", "Face_file_path", "Add_equation", "Density",
                   "Viscosity", "Value", "Output", "LS", "Linear_algebra", "Add_BC", "Type", "Time_dependence",
                   "Profile", "Impose_flux", "Spatial_profile_file_path", "Temporal_values_file_path"}


@pytest.fixture(scope="module")
def mesh_dir(tmp_path_factory):
    from tube import write_tube_mesh_dir

    return write_tube_mesh_dir(tmp_path_factory.mktemp("svmp") / "mesh", length_mm=4.0, edge_mm=0.6)


def _xml(files):
    return ET.fromstring(files[SOLVER_FILE])


def _bcs(root):
    return {bc.get("name"): {child.tag: (child.text or "").strip() for child in bc} for bc in root.iter("Add_BC")}


def test_every_element_is_one_of_svmultiphysics_fluid_examples(mesh_dir):
    mesh = read_mesh_dir(mesh_dir)
    for case in (SvmpCase(), SvmpCase(profile="parabolic", outlet_resistance_Pa_s_per_mL=50.0),
                 SvmpCase(waveform=((0.0, 1.0), (0.5, 3.0), (1.0, 1.0))),
                 SvmpCase(inflow=Inflow.from_user(None, 1e-4))):
        root = _xml(svmp_case_files(mesh, case))
        tags = {element.tag for element in root.iter() if isinstance(element.tag, str)}
        assert tags <= FLUID_EXAMPLE_ELEMENTS | BC_PARAMETER_ELEMENTS, tags - FLUID_EXAMPLE_ELEMENTS
        assert ELEMENTS_WE_USE & tags >= {"Add_equation", "Add_BC", "Profile"}
        assert root.find("Add_equation").get("type") == "fluid"
        assert {bc["Profile"] for bc in _bcs(root).values() if "Profile" in bc} <= PROFILE_NAMES
    assert ELEMENTS_WE_USE <= FLUID_EXAMPLE_ELEMENTS | BC_PARAMETER_ELEMENTS


def test_the_steady_case_is_ours_in_mm_g_s(mesh_dir, tmp_path):
    mesh = read_mesh_dir(mesh_dir)
    written = write_svmp_case(mesh, tmp_path, SvmpCase())
    assert written[0].name == SOLVER_FILE and all(p.is_file() for p in written)
    root = ET.parse(tmp_path / SOLVER_FILE).getroot()
    faces = {f.get("name"): f.find("Face_file_path").text.strip() for f in root.iter("Add_face")}
    assert faces == {f.name: f"mesh-surfaces/{f.name}.vtp" for f in mesh.faces}
    assert all((mesh_dir / path).is_file() for path in faces.values())
    assert float(root.find("Add_equation/Density").text) == pytest.approx(1.05e-3)
    assert float(root.find("Add_equation/Viscosity/Value").text) == pytest.approx(0.002)
    bcs = _bcs(root)
    assert set(bcs) == set(faces)
    inlet = bcs["inlet"]
    assert inlet["Type"] == "Dir" and inlet["Impose_flux"] == "true" and inlet["Profile"] == "User_defined"
    assert float(inlet["Value"]) == pytest.approx(-DEFAULT_FLOW_ML_MIN * 1000 / 60)      # mm^3/s, into the domain
    assert bcs["outlet"] == {"Type": "Neu", "Time_dependence": "Steady", "Value": "0.0"}
    assert bcs["wall"] == {"Type": "Dir", "Time_dependence": "Steady", "Value": "0.0"}
    # the per-node profile: every node of the inlet face file once, by GlobalNodeID - 1, 0 on the rim
    table = np.loadtxt(tmp_path / inlet["Spatial_profile_file_path"])
    face = pv.read(mesh_dir / "mesh-surfaces" / "inlet.vtp")
    assert sorted(table[:, 0].astype(int)) == sorted(np.asarray(face.point_data["GlobalNodeID"]) - 1)
    assert table[:, 1].max() == pytest.approx(1.0) and table[:, 1].min() == 0.0
    rim = np.unique(face.extract_feature_edges(boundary_edges=True, feature_edges=False, manifold_edges=False)
                    .point_data["GlobalNodeID"]) - 1
    assert np.all(table[np.isin(table[:, 0], rim), 1] == 0.0)


def test_resistance_outlets_and_a_pulsatile_waveform(mesh_dir, tmp_path):
    mesh = read_mesh_dir(mesh_dir)
    waveform = tmp_path / "waveform.csv"
    waveform.write_text("# time s, inflow mL/min\n0.0, 1.0\n0.25, 2.0\n0.5, 1.0\n0.75, 0.5\n1.0, 1.0\n")
    case = SvmpCase(outlet_resistance_Pa_s_per_mL=80.0, waveform=read_waveform(waveform), cycles=2,
                    steps_per_cycle=50, profile="parabolic")
    files = svmp_case_files(mesh, case)
    root = _xml(files)
    bcs = _bcs(root)
    assert bcs["outlet"] == {"Type": "Neu", "Time_dependence": "Resistance", "Value": "0.08"}
    inlet = bcs["inlet"]
    assert inlet["Time_dependence"] == "Unsteady" and inlet["Profile"] == "Parabolic"
    lines = files[inlet["Temporal_values_file_path"]].splitlines()
    assert lines[0] == "5 2"
    flows = np.array([[float(v) for v in ln.split()] for ln in lines[1:]])
    np.testing.assert_allclose(flows[:, 1], -np.array([1.0, 2.0, 1.0, 0.5, 1.0]) * 1000 / 60)
    general = {c.tag: c.text.strip() for c in root.find("GeneralSimulationParameters")}
    assert general["Number_of_time_steps"] == "100" and float(general["Time_step_size"]) == pytest.approx(0.02)
    assert general["Start_saving_after_time_step"] == "51"                  # the last period is saved


def test_bad_cases_are_refused(tmp_path, capsys):
    with pytest.raises(InputError, match="profile must be one of"):
        SvmpCase(profile="womersley")
    with pytest.raises(InputError, match="uniform inlet velocity"):
        SvmpCase(inflow=Inflow.from_user(None, 1e-4), waveform=((0.0, 1.0), (1.0, 1.0)))
    bad = tmp_path / "wave.txt"
    bad.write_text("0 1\n0 2\n")
    with pytest.raises(InputError, match="times must increase"):
        read_waveform(bad)
    surface = tmp_path / "s.vtp"
    surface.write_text("never read")
    assert main(["mesh", "-i", str(surface), "-o", str(tmp_path / "m"), "--viscosity", "0.003"]) == 2
    assert "apply with --export svmp" in capsys.readouterr().err
