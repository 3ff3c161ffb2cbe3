# The CPU configuration (configs/cpu64.yaml) with the template placed on the FEM's own
# segmentation before the deformation stages (`template_placement: segmentation`, ours; the
# paper's fixed placement is configs/cpu64.yaml). Trained by fine-tuning the cpu64 run:
#   kidmesh train --data data/phantom_cohort --out runs/cpu64_placed --config configs/cpu64_placed.yaml \
#       --init-from runs/cpu64/best.pt
# CPU configuration of the shipped model: 64^3 input at 2 mm (a 128 mm field of view, the
# whole hydronephrotic collecting system of a child), FEM widths 8-16-32-64-128 (half the
# paper's), template of 162 vertices, five deformation stages, two VU steps (162 -> ~640 ->
# ~2500 vertices before filtering). Everything else is the paper's.
model:
  input_size: 64
  voxel_mm: 2.0
  channels: [8, 16, 32, 64, 128]
  template_vertices: 162
  template_projection: shape
  template_placement: segmentation
  stage_levels: [[0], [1], [2], [3], [4]]
  vu_steps: 2
  neighbourhood: learned
  offset_init: grid
  attention: cosine
  vertex_filter: two_sided
loss:
  chamfer: 1.0
  laplacian: 0.1
  normal: 0.1
  edge: 0.1
  area: 1.0
  seal: 0.1
train:
  steps: 20000
  batch_size: 1
  # 3e-4 rather than the paper's 1e-4: the CPU budget allows far fewer steps.
  learning_rate: 3.0e-4
  seed: 1
  threads: 1
  checkpoint_every: 25
  validate_every: 250
  max_val_cases: 16
