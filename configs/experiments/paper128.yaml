# The paper's configuration (section III and IV-B): 128^3 input at 1 mm, U-Net widths
# 16-32-64-128-256, 162-vertex template, five deformation stages, three unpooling steps. GPU.
# Lineage and results: configs/experiments/README.md.
model:
  input_size: 128
  voxel_mm: 1.0
  channels: [16, 32, 64, 128, 256]
  template_vertices: 162
  template_projection: shape
  stage_levels: [[0], [1], [2], [3], [4]]
  vu_steps: 3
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
  steps: 100000
  batch_size: 1
  learning_rate: 1.0e-4
  seed: 0
  threads: 4
  checkpoint_every: 1000
  validate_every: 2000
