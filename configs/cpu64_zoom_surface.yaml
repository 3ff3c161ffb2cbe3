# The zoomed CPU configuration (configs/cpu64_zoom.yaml) with the deformation starting from the
# closed genus-0 surface of the FEM's own segmentation of the second crop
# (`template_placement: segmentation_surface`, ours; kidmesh/start_mesh/segmentation_surface.py), decimated to
# about 400 vertices; where that surface has handles, from the moment-placed template. Trained
# by fine-tuning the zoomed run with its displacement heads zeroed:
#   kidmesh train --data data/phantom_cohort_1mm --out runs/cpu64_zoom_surface \
#       --config configs/cpu64_zoom_surface.yaml --init-from runs/cpu64_zoom/best.pt --reset-heads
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
  chamfer: 1.0
  laplacian: 0.1
  # 0 rather than the paper's 0.1: its target is the nearest normal of the unsmoothed
  # marching-cubes pseudo-gold, a staircase whose facets a smooth start surface cannot follow;
  # with 0.1 the fine-tuned stages lowered validation Dice from 0.86 (step 0) to 0.59 (step 250)
  # while the normal term stayed the largest loss term (about 1.2 of 1.3 summed over stages).
  normal: 0.0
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
