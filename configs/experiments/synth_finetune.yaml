# The shipped network (configs/shipped.yaml) fine-tuned on domain-randomised images of synthetic
# abdomens (`train.data_source: scenes`): a new image of a training scene every step, from the
# phantom-trained weights (`--init-from`).
# Lineage and results: configs/experiments/README.md.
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
  steps: 4000
  batch_size: 1
  # The paper's 1e-4: fine-tuning.
  learning_rate: 1.0e-4
  seed: 1
  threads: 1
  data_source: scenes
  data_workers: 1
  checkpoint_every: 50
  validate_every: 250
  max_val_cases: 32
  shift_mm: 3.0
  zoom_first_crop_share: 0.25
