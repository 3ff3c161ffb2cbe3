# KidMesh workflow configuration: science only (how to run goes in workflow/profiles/).
# Checked at start against workflow/schemas/config.schema.yaml and by foundation/config_check.py:
# what the workflow cannot honour is refused, naming the key, before any job starts.

# Where results go; every output of the workflow lies below this folder.
results: results

# Patients sheet (TSV: patient, stage, image; optional series, segmentation, mask, surface_true,
# center, side, outlet, inlets; README "Your own data").
# Empty: the workflow's first rule generates the synthetic demo cohort below and runs on it.
patients: ""

demo:
  out: demo_data
  patients: 1
  seed: 7
  size: 128          # voxels per axis of the synthetic MRU volume
  voxel_mm: 1.0
  snr: 20.0

preprocess:
  spacing_mm: 2.0    # isotropic spacing of the network input
  size: 64           # voxels per axis of the network input (64 x 2 mm = 128 mm field of view)

reconstruct:
  # kidmesh: the shipped network (default). classical: threshold + the paper's post-processing.
  # Their accuracy, and the pressure drops on their surfaces against the exact one:
  # benchmarks/results_network.md ("Shipped: the first crop's scale and a second look").
  method: kidmesh
  weights: ""        # empty: the weights shipped with the package (their crop comes with them)
  device: auto
  # Without a centre in the sheet: auto (the learned locator on images a body wide, the hand rules
  # on crops around one kidney), rules or learned. benchmarks/results_network.md, "The learned locator".
  locator: auto
  locator_weights: ""   # with learned or auto: its weights file; empty: the shipped one
  classical_spacing_mm: 1.0   # crop of the classical method: finer than the network's, so that
  classical_size: 128         # the 1-3 mm UPJ and ureter survive thresholding

mesh:
  edge_mm: 0.6       # target edge length of the tetrahedra; fine enough for a 1-2 mm UPJ
  single_inlet: false
  extension_radii: 0.0

physics:
  model: stokes                  # stokes or navier-stokes
  viscosity_Pa_s: 0.002          # urine, the paper's Table 4
  density_kg_m3: 1050.0
  flow_rate_mL_min: 1.0          # per kidney, physiological

sweeps:
  # Each list adds its values to the base value (physics.viscosity_Pa_s, physics.flow_rate_mL_min,
  # mesh.edge_mm); the base value alone, or an empty list, runs the base case only, and the report
  # says what that leaves out.
  viscosity_Pa_s: [0.0018, 0.002, 0.0022]   # the paper's +-10 %
  flow_rate_mL_min: [1.0, 5.0, 10.0]        # pressure-flow curve; 10 mL/min = Whitaker perfusion
  # Model of the swept inflows (the base inflow keeps physics.model). stokes keeps `make demo`
  # within 15 minutes on 2 cores; at 5-10 mL/min the UPJ jet makes inertia matter, and the
  # Navier-Stokes solves cost much more (benchmarks/results_solve.md). For a Whitaker-test number
  # set navier-stokes: each swept Navier-Stokes inflow then starts from (and waits for) the next
  # lower one's solution. Every report states the model next to the numbers.
  flow_model: stokes
  mesh_edge_mm: [0.9, 0.6, 0.4]             # three meshes or more: grid convergence index; two: their change

pyeloplasty:
  # virtual: true adds a stage "virtual" to every patient with a pre-operative stage: `kidmesh
  # pyeloplasty` widens the pre-operative UPJ into an Anderson-Hynes funnel, then the base mesh,
  # the base solve and the viscosity and flow-rate sweeps on that mesh (no mesh study); the report
  # shows it beside pre and post. A pre-operative surface with no narrowing fails that stage alone.
  virtual: false
  radius_mm: 0.0       # anastomosis radius; 0: the ureter's radius below the narrowing
  reduce_pelvis: 0.0   # fraction of the pelvis radius removed, 0-0.5 (0: no reduction)

uncertainty:
  # samples > 0 adds `kidmesh uncertainty` to every stage (and to the virtual post when it is on):
  # K surfaces moved along their normals by smooth random fields of RMS sigma_mm, each carried to a
  # mesh (edge_mm > 0: meshed again at that edge; 0: the base mesh moved with it) and solved with
  # Stokes at the base inflow and viscosity; the report gives each number as median [5 %, 95 %] and
  # the Whitaker class as "obstructed in k of K". 0: off (the demo's time).
  samples: 0
  # 0.31 mm: the ASSD of the shipped network (reconstruct.method kidmesh, the default) on the
  # phantom test split, benchmarks/results_network.md ("Shipped: the first crop's scale and a
  # second look", test split table); for method classical take its own (1.74 mm mean there).
  sigma_mm: 0.31
  # 1.2 mm: twice mesh.edge_mm's 0.6 mm, to bound the ensemble's cost. 0 moves the base mesh instead
  # (no fTetWild per sample: 1.1-3.5x the base mesh and solve at K = 5 against 8-18x, but it fails
  # on thin tubes one or two tetrahedra wide; benchmarks/results_planning.md, section 8)
  edge_mm: 1.2
  seed: 0
