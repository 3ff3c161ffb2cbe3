# Second step of the shipped CPU model: configs/cpu64_zoom_fem.yaml continued at the paper's
# learning rate, from that run's best weights (validation Dice 0.912 at step 750; later steps at
# 3e-4 swung between 0.83 and 0.91). Trained by
#   kidmesh train --data data/phantom_cohort_1mm --out runs/fem_zoom_lr \
#       --config configs/cpu64_zoom_fem_lr.yaml --init-from runs/fem_zoom/best.pt
# The model: configs/cpu64_zoom_surface.yaml with the FEM alone trained further on
# the zoom crops. Every reconstruction weight is 0, so training builds no meshes (1.3 s a step on
# 2 threads instead of 3 s) and the displacement heads stay as zeroed by --reset-heads: the output
# is the start surface of the FEM's segmentation. Why the stages are not trained:
# benchmarks/results_network.md, "Why the stages make the start worse". Trained by
#   kidmesh train --data data/phantom_cohort_1mm --out runs/fem_zoom \
#       --config configs/cpu64_zoom_fem.yaml --init-from runs/cpu64_zoom/best.pt --reset-heads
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
  # The paper's 1e-4: at 3e-4 the validation Dice of the first run swung between 0.83 and 0.91.
  learning_rate: 1.0e-4
  seed: 1
  threads: 2
  checkpoint_every: 25
  validate_every: 250
  max_val_cases: 32
  # The first pass's centring error (a 2 mm segmentation) and the training share of first crops.
  shift_mm: 3.0
  zoom_first_crop_share: 0.25
