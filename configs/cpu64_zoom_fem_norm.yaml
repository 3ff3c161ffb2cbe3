# Measured, not shipped: configs/cpu64_zoom_fem_lr.yaml with the second crop taking the first
# crop's intensity constants (`zoom_normalization: first_crop`). With its own z-score, a large
# system filling the tighter second crop raised the crop's mean and spread, urine landed at a
# lower z-score than the FEM had learned, and the second pass lost the system. This run fixes
# that on fresh volumes (Dice 86.3 -> 89.9 % on 32), but on the demo patient its pre surface
# gives a fourfold pressure drop and its post surface fails volume meshing, so the shipped
# weights stay those of cpu64_zoom_fem_lr.yaml (benchmarks/results_network.md, "The zoomed
# crop's intensity scale"). The FEM alone is fine-tuned, as in its parent run; trained by
#   kidmesh train --data data/phantom_cohort_1mm --out runs/fem_norm \
#       --config configs/cpu64_zoom_fem_norm.yaml --init-from runs/fem_zoom_lr/best.pt
# (best validation Dice 0.908 at step 750 of 2000).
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
