"""The ensemble run: sample, mesh, solve, and the band, into one output folder.

    run_uncertainty(SURF, MESHDIR, RESDIR, OUT, EnsembleOptions(samples=10, sigma_mm=0.31))

Two ways to carry a sample to a mesh, by `EnsembleOptions.edge_mm`:
- None: the base mesh follows the sample (`cfd.uncertainty.morph`): the same
  tetrahedra and caps moved, so no fTetWild run, no moved cap, and no mesher noise in the band;
  the base solve is the reference. A sample the mesh cannot follow is replaced by its next draw.
- a number (the CLI's and the workflow's default, DEFAULT_EDGE_MM): every sample is capped at
  the base mesh's landmarks and meshed again at that edge (`cfd.volume_mesh.mesh_from_surface`),
  which also holds where the base mesh cannot follow (offsets of half a thin tube's radius where
  the tube is one or two tetrahedra wide); the
  unperturbed surface is meshed and solved the same way as the reference (`reference/`), unless
  the edge is the base mesh's own. A sample whose caps land elsewhere than the base mesh's (a
  landmark snapped to another tube end of the sample's centerline: `BaseCase.moved_cap`) is
  replaced by its next draw.
Every solve is Stokes at the base inflow, viscosity and density, in this process
(`cfd.solve.solve_mesh_dir`). OUT (written atomically: nothing is left on failure) holds
`band.json`, `reference/` where there is one, and `sample_NN/` (`surface.vtp`, `mesh/`, `flow/`).
A sample whose vertices equal the surface's is the reference and is not solved again.
"""
from __future__ import annotations

import json
import math
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from cfd import sweeps as sw
from cfd.meshdir import TaggedMesh, read_mesh_dir, write_mesh_dir
from cfd.solve import solve_mesh_dir
from cfd.surface import read_surface, require_simulation_ready, write_surface
from cfd.uncertainty.band import QUANTITIES, band_record
from cfd.uncertainty.base_case import BaseCase, read_base_case
from cfd.uncertainty.ensemble import MAX_DRAWS, BaseSurface, draw_sample
from cfd.uncertainty.morph import MorphFailed, morphed_mesh
from cfd.volume_mesh import MeshOptions, PipelineOptions, mesh_from_surface
from foundation.atomic import atomic_directory
from foundation.errors import ComputationError, KidMeshError
from foundation.provenance import provenance

DEFAULT_EDGE_MM = 1.2
"""Twice the workflow's 0.6 mm base edge: about an eighth of the tetrahedra away from the caps."""
BAND_FILE = "band.json"


class DrawRejected(ComputationError):
    """A sample's cap is not where the base mesh's is, or the base mesh cannot follow the sample:
    the draw is replaced by the next one."""


@dataclass(frozen=True)
class EnsembleOptions:
    """samples K; sigma_mm the RMS normal offset (mm); edge_mm None to move the base mesh with
    each sample, or the target tetrahedron edge (mm) to mesh every sample again; seed of the
    random fields; max_draws per sample; threads of fTetWild (0: all)."""

    samples: int
    sigma_mm: float
    edge_mm: float | None = None
    seed: int = 0
    max_draws: int = MAX_DRAWS
    threads: int = 0


def _solved(folder: Path, case: BaseCase, mesh_s: float) -> dict[str, Any]:
    """Solve folder/mesh into folder/flow (Stokes at the base inflow); its numbers and counts."""
    t1 = time.perf_counter()
    summary = solve_mesh_dir(folder / "mesh", folder / "flow", model="stokes", viscosity=case.viscosity_Pa_s,
                             density=case.density_kg_m3, flow_rate_ml_min=case.flow_rate_mL_min, write_p2=False)
    numbers = {k: sw.summary_value(summary, k) for k in QUANTITIES}
    return {**numbers, "tetrahedra": int(summary["mesh"]["tetrahedra"]), "dofs": int(summary["dofs"]),
            "mesh_s": round(mesh_s, 3), "solve_s": round(time.perf_counter() - t1, 3)}


def _morph_and_solve(vertices: np.ndarray, faces: np.ndarray, moved: np.ndarray, base_mesh: TaggedMesh,
                     case: BaseCase, folder: Path, name: str) -> dict[str, Any]:
    """The base mesh moved with the sample (`moved` (V, 3) mm, the surface's vertices displaced)
    into folder/mesh, solved into folder/flow. DrawRejected when the mesh cannot follow it."""
    t0 = time.perf_counter()
    try:
        mesh = morphed_mesh(base_mesh, vertices, faces, moved)
    except MorphFailed as err:
        raise DrawRejected(f"{name}: {err.problem}") from None
    write_mesh_dir(mesh, folder / "mesh")
    numbers = _solved(folder, case, time.perf_counter() - t0)
    return {**numbers, "peeled_wall_slivers": int(mesh.provenance.get("peeled_wall_slivers", 0))}


def _mesh_and_solve(vertices: np.ndarray, faces: np.ndarray, case: BaseCase, options: EnsembleOptions,
                    folder: Path, name: str, sample: bool = True) -> dict[str, Any]:
    """Mesh one surface into folder/mesh and solve it into folder/flow; its numbers and counts.
    For a `sample`, a mesh that fails at the base landmarks or puts a cap elsewhere raises
    DrawRejected (the draw is replaced)."""
    pipeline = PipelineOptions(outlets=list(case.outlets), inlets=list(case.inlets), single_inlet=case.single_inlet,
                               edge_mm=options.edge_mm, extension_radii=case.extension_radii,
                               clip_radii=case.clip_radii,
                               mesh=MeshOptions(stop_energy=case.stop_energy, num_threads=options.threads,
                                                seed=case.mesh_seed))
    t0 = time.perf_counter()
    try:
        result, _ = mesh_from_surface(vertices, faces, pipeline, source=name)
    except KidMeshError as err:
        raise (DrawRejected if sample else ComputationError)(
            f"{name}: meshing at the base landmarks failed ({err.problem}); a smaller --sigma-mm or a finer "
            "--edge-mm may help") from None
    moved = case.moved_cap(result.mesh.faces)
    if moved is not None:
        raise DrawRejected(f"{name}: {moved} (its landmark snapped to another tube end)")
    write_mesh_dir(result.mesh, folder / "mesh")
    return _solved(folder, case, time.perf_counter() - t0)


def _sample(base: BaseSurface, vertices: np.ndarray, case: BaseCase, options: EnsembleOptions, folder: Path,
            i: int, reference: dict[str, Any], displacement,
            base_mesh: TaggedMesh | None) -> tuple[Any, bool, dict[str, Any]]:
    """(sample, equal to the surface, its numbers): sample i drawn, written to folder/surface.vtp,
    carried to a mesh (the `base_mesh` moved, or meshed again when it is None) and solved; a draw
    whose caps moved, or that the base mesh cannot follow, is replaced by the next draw."""
    known = None if displacement is None else (lambda rng: displacement(i, rng))
    sample = draw_sample(base, options.sigma_mm, options.seed, i, options.max_draws, known)
    while True:
        write_surface(folder / "surface.vtp", sample.vertices, base.faces)
        if np.array_equal(sample.vertices, vertices):
            return sample, True, dict(reference)
        try:
            if base_mesh is not None:
                return sample, False, _morph_and_solve(vertices, base.faces, sample.vertices, base_mesh, case,
                                                       folder, f"sample {i + 1}")
            return sample, False, _mesh_and_solve(sample.vertices, base.faces, case, options, folder, f"sample {i + 1}")
        except DrawRejected as err:
            shutil.rmtree(folder / "mesh", ignore_errors=True)
            sample = draw_sample(base, options.sigma_mm, options.seed, i, options.max_draws, known,
                                 first_draw=sample.draw + 1, rejected=(*sample.rejected, err.problem))


def run_uncertainty(surface: str | Path, mesh_dir: str | Path, results_dir: str | Path, out_dir: str | Path,
                    options: EnsembleOptions,
                    displacement: Callable[[int, np.random.Generator], np.ndarray] | None = None) -> dict[str, Any]:
    """Write OUT (module docstring) and return the band record (also OUT/band.json).
    `displacement(i, rng) -> (V,) mm` replaces the random field of sample i (a known offset). Raises
    InputError (bad or inconsistent inputs), NotAcceptedError (the surface is not simulation-ready),
    ComputationError (no valid sample within max_draws, a failed mesh or solve)."""
    surface, mesh_dir, results_dir, out_dir = map(Path, (surface, mesh_dir, results_dir, out_dir))
    start = time.perf_counter()
    case = read_base_case(surface, mesh_dir, results_dir)
    vertices, faces = read_surface(surface)
    require_simulation_ready(vertices, faces, surface)
    base = BaseSurface.of(vertices, faces)
    with atomic_directory(out_dir) as tmp:
        base_mesh = read_mesh_dir(mesh_dir) if options.edge_mm is None else None
        if base_mesh is not None or (case.edge_mm is not None and math.isclose(options.edge_mm, float(case.edge_mm))):
            reference = dict(case.values, same_as_base=True)     # the base mesh is the samples' setting already
        else:
            reference = _mesh_and_solve(vertices, faces, case, options, tmp / "reference", "the reference surface",
                                        sample=False)
        samples, solved = [], []
        for i in range(options.samples):
            sample, same, numbers = _sample(base, vertices, case, options, tmp / f"sample_{i + 1:02d}", i,
                                            reference, displacement, base_mesh)
            samples.append({**sample.record(), "same_as_reference": same, **numbers})
            solved.append(numbers)
        record = {"band": band_record(case.values, reference, solved, case.flow_rate_mL_min),
                  "options": asdict(options), "base": case.record(), "reference": reference, "samples": samples,
                  "method": ("the base mesh moved with each sample (cfd.uncertainty.morph); Stokes at the base "
                             "inflow and viscosity" if base_mesh is not None else
                             "each sample meshed again; its number = the base number x (sample / reference), both "
                             "on the coarse mesh settings (cfd.uncertainty.band); Stokes at the base inflow and "
                             "viscosity"),
                  "units": {"pressure": "Pa and cmH2O", "resistance": "Pa.s/mL", "wss": "Pa", "length": "mm"}}
        wall = time.perf_counter() - start
        record["cost"] = {"wall_time_s": round(wall, 3), "base_mesh_and_solve_s": case.wall_time_s,
                          "ratio_to_base": None if not case.wall_time_s else round(wall / case.wall_time_s, 3)}
        record["provenance"] = provenance(inputs={"surface": surface, "mesh_report": mesh_dir / "mesh_report.json",
                                                  "summary": results_dir / "summary.json"},
                                          parameters=asdict(options), wall_time_s=wall)
        (tmp / BAND_FILE).write_text(json.dumps(record, indent=2, default=str), encoding="utf-8")
    return record
