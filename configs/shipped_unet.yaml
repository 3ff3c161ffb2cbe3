# The U-Net's recipe (the FEM of the shipped weights, kidmesh/assets/kidmesh_cpu64.pt): `kidmesh
# train` without --stages-only uses it by default. Its tensors come from a chain of fine-tuning runs
# (configs/experiments/README.md, rows 1-6); this file alone, from scratch, trains the same network
# but not the same weights. The shipped file's whole configuration, with its deformation stages,
# is configs/shipped.yaml.
model:
  input_size: 64
  voxel_mm: 2.0
  channels: [8, 16, 32, 64, 128]
  template_vertices: 162
  template_projection: shape
  template_placement: segmentation_surface
  surface_start_vertices: 400
  zoom: true
  zoom_fill: 0.75
  zoom_min_mm: 0.8
  zoom_normalization: first_crop
  stage_levels: [[0], [1], [2], [3], [4]]
  vu_steps: 2
  neighbourhood: learned
  offset_init: grid
  attention: cosine
  vertex_filter: two_sided
loss:
  chamfer: 0.0
  laplacian: 0.0
  normal: 0.0
  edge: 0.0
  area: 0.0
  seal: 0.0
train:
  steps: 20000
  batch_size: 1
  # The paper's 1e-4 (3e-4 made validation Dice swing: configs/experiments/README.md).
  learning_rate: 1.0e-4
  seed: 1
  threads: 2
  checkpoint_every: 25
  validate_every: 250
  max_val_cases: 32
  # The first pass's centring error (a 2 mm segmentation) and the training share of first crops.
  shift_mm: 3.0
  zoom_first_crop_share: 0.25
