# The first CPU run: 64^3 input at 2 mm, U-Net widths 8-16-32-64-128 (half the paper's), the
# fixed 162-vertex template, five deformation stages, two unpooling steps; the rest is the paper's.
# Lineage and results: configs/experiments/README.md.
model:
  input_size: 64
  voxel_mm: 2.0
  channels: [8, 16, 32, 64, 128]
  template_vertices: 162
  template_projection: shape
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
