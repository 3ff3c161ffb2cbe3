# cpu64_placed with two crops (`zoom: true`): the mesh is predicted on a second crop framing the
# first crop's segmentation.
# Lineage and results: configs/experiments/README.md.
model:
  input_size: 64
  voxel_mm: 2.0
  channels: [8, 16, 32, 64, 128]
  template_vertices: 162
  template_projection: shape
  template_placement: segmentation
  zoom: true
  zoom_fill: 0.75
  zoom_min_mm: 0.8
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
  # The first pass's centring error (a 2 mm segmentation) and the training share of first crops.
  shift_mm: 3.0
  zoom_first_crop_share: 0.25
