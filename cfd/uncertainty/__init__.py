"""The uncertainty band on a stage's urodynamic numbers (issue 22, item 2).

One surface (world mm) becomes an ensemble of K plausible surfaces: the surface moved along its
vertex normals by a smooth, seeded random field of RMS amplitude `sigma_mm` (an assumed
reconstruction error; its calibration: benchmarks/results_planning.md), each sample checked simulation-ready and redrawn a bounded number of times
when not. Every sample is capped at the base mesh's inlets and outlet (their landmarks), meshed
coarsely and solved with Stokes at the base inflow and viscosity; so is the unperturbed surface
on the same coarse mesh settings (the reference). Each sample's number is the base solve's
number times the sample's ratio to that reference, so that the coarse mesh's discretisation
error cancels and sigma 0 gives back the base number exactly. The band is the median and the
5-95 % interval over the samples, the Whitaker class a count ("obstructed in k of K").

Modules, each importing only those above it: `arguments` (the options, no heavy imports),
`field` (vertex normals and areas, the random plane-wave field), `ensemble` (the checked
samples), `band` (the statistics), `base_case` (what the base mesh and solve give: landmarks,
meshing options, inflow, viscosity, the base numbers), `run` (mesh, solve, write).
"""
