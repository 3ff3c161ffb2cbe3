"""`kidmesh uncertainty` end to end on a pelvis with a straight ureter, where the answer is known:
sigma 0 gives back the base numbers exactly, and a uniform normal offset of +-d gives pressure
drops within the Poiseuille values of the ureter's radius r +- d (the ureter holds nearly all of
the pressure drop: dp = 8 mu L Q / (pi r^4)), whether the base mesh follows each sample (the
--move-base-mesh) or each sample is meshed again (--edge-mm, the default)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from cfd.lumen import Tube, lumen_from_tubes
from cfd.meshdir import read_mesh_dir
from cfd.surface import read_surface, write_surface
from cfd.uncertainty.morph import morphed_mesh
from cfd.uncertainty.run import EnsembleOptions, run_uncertainty
from kidmesh.cli import main

pytestmark = pytest.mark.slow          # three fTetWild runs of a few tens of seconds each, eight solves
EDGE = "0.8"


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    folder = tmp_path_factory.mktemp("unc")
    v, f = lumen_from_tubes([Tube((0, 0, 0), (0, 0, 0), 3, 3), Tube((0, 0, -2), (0, 0, -18), 1.0, 1.0),
                             Tube((0, 0, 2), (0, 0, 6), 1.5, 1.5)], spacing_mm=0.3)
    write_surface(folder / "s.vtp", v, f)
    assert main(["mesh", "-i", str(folder / "s.vtp"), "-o", str(folder / "mesh"), "--edge-mm", EDGE,
                 "--threads", "1", "--stop-energy", "30"]) == 0
    assert main(["solve", "-m", str(folder / "mesh"), "-o", str(folder / "flow"), "--no-p2-file"]) == 0
    return folder


def test_sigma_zero_gives_the_base_numbers_exactly(base, tmp_path, capsys):
    out, copy = tmp_path / "band", tmp_path / "band_copy.json"
    assert main(["uncertainty", "-i", str(base / "s.vtp"), "--mesh-dir", str(base / "mesh"), "--results",
                 str(base / "flow"), "-o", str(out), "--samples", "3", "--sigma-mm", "0", "--move-base-mesh", "--json",
                 str(copy)]) == 0
    record = json.loads((out / "band.json").read_text())
    assert json.loads(copy.read_text())["band"] == record["band"]
    summary = json.loads((base / "flow" / "summary.json").read_text())
    for key, q in record["band"]["quantities"].items():
        assert q["median"] == q["p5"] == q["p95"] == summary[key]
    assert all(s["same_as_reference"] for s in record["samples"]) and "obstructed in 0 of 3" in capsys.readouterr().out


@pytest.mark.parametrize("edge", [None, float(EDGE)], ids=["base mesh moved", "meshed again"])
def test_a_uniform_offset_gives_the_poiseuille_pressure_drops_of_r_plus_minus_d(base, tmp_path, edge):
    d = 0.1
    offsets, n = {0: d, 1: -d}, len(read_surface(base / "s.vtp")[0])
    record = run_uncertainty(base / "s.vtp", base / "mesh", base / "flow", tmp_path / "band",
                             EnsembleOptions(samples=2, sigma_mm=d, edge_mm=edge, threads=1),
                             displacement=lambda i, rng: np.full(n, offsets[i]))
    faces = json.loads((base / "mesh" / "faces.json").read_text())["faces"]
    r = next(x["radius_mm"] for x in faces if x["role"] == "outlet")      # the ureter's radius, from its cap area
    if edge is None:        # the same tetrahedra; the outlet cap grows and shrinks with the wall
        moved = [json.loads((tmp_path / "band" / f"sample_0{k}" / "mesh" / "faces.json").read_text())["faces"]
                 for k in (1, 2)]
        radii = [next(x["radius_mm"] for x in m if x["role"] == "outlet") for m in moved]
        assert radii[0] == pytest.approx(r + d, abs=0.3 * d) and radii[1] == pytest.approx(r - d, abs=0.3 * d)
        assert record["method"].startswith("the base mesh moved")
    q = record["band"]["quantities"]["pressure_drop_Pa"]
    wider, narrower = q["samples"]
    assert wider < q["base"] < narrower
    # within the analytic values of r + d and r - d, and most of the way there (the pelvis adds little)
    assert q["base"] * (r / (r + d)) ** 4 <= wider <= q["base"] * (1 - 0.6 * (1 - (r / (r + d)) ** 4))
    assert q["base"] * (1 + 0.6 * ((r / (r - d)) ** 4 - 1)) <= narrower <= q["base"] * (r / (r - d)) ** 4
    assert [s["rms_displacement_mm"] for s in record["samples"]] == pytest.approx([d, d], rel=0.05)


@pytest.mark.parametrize("kind", ["translation", "scaling"])
def test_the_base_mesh_follows_a_translated_or_scaled_surface_exactly(base, kind):
    """A linear displacement of the surface keeps planar caps planar: every boundary node of the moved
    mesh, on the wall and on the caps, lands where the same map sends it; the interior nodes follow
    smoothly (the stiffened extension is exact for a translation only)."""
    v, f = read_surface(base / "s.vtp")
    mesh = read_mesh_dir(base / "mesh")
    centre = v.mean(axis=0)

    def mapped(x):
        return x + [0.3, -0.2, 0.5] if kind == "translation" else centre + 1.05 * (x - centre)

    moved = morphed_mesh(mesh, v, f, mapped(v))
    error = np.linalg.norm(moved.points_mm - mapped(mesh.points_mm), axis=1)
    on_boundary = np.zeros(len(error), dtype=bool)
    on_boundary[mesh.boundary_faces.ravel()] = True
    # wall nodes sit within fTetWild's envelope of the surface, not on it: micrometres off the map
    assert error[on_boundary].max() < 2e-3
    shift = np.linalg.norm(mapped(mesh.points_mm) - mesh.points_mm, axis=1).max()
    assert error.max() < (1e-9 if kind == "translation" else 0.1 * shift)
    outlet = [x for x in mesh.faces if x.role == "outlet"][0]
    moved_outlet = [x for x in moved.faces if x.role == "outlet"][0]
    scale = 1.0 if kind == "translation" else 1.05
    assert moved_outlet.area_mm2 == pytest.approx(scale ** 2 * outlet.area_mm2, rel=1e-3)
    assert moved.provenance["peeled_wall_slivers"] == 0
