# Run 19: the shipped stages (run 17 at step 3000, `--init-from`) with the shipped inference limits
# on in training too: the second stage trained further with its wall limit at 0.05 (run 17 trained
# it at 0.15, and 0.05 was chosen at inference on validation), then the third stage.
# `kidmesh train --stages-only --unet-from kidmesh/assets/kidmesh_cpu64.pt --init-from
# kidmesh/assets/kidmesh_cpu64.pt --data data/phantom_cohort_1mm --out runs/stages_wall005
# --config configs/experiments/stages_wall005.yaml --cache runs/stage_cache`
model:
  input_size: 64
  voxel_mm: 2.0
  channels: [8, 16, 32, 64, 128]
  template_vertices: 162
  template_placement: segmentation_surface
  surface_start_vertices: 400
  zoom: true
  zoom_fill: 0.75
  zoom_min_mm: 0.8
  zoom_normalization: first_crop
  # Three stages on the two finest FEM levels (the first also on the 16^3 level), unpooled before
  # the last two: about 400, 1600 and 6400 vertices (no vertex filter).
  stage_levels: [[2, 3, 4], [3, 4], [3, 4]]
  vu_steps: 2
  # The stages see the FEM maps and the crop along each vertex's normal (the profile), at the
  # vertex itself (no learned neighbourhood, no attention across vertices), with no BatchNorm.
  neighbourhood: none
  fsm_gcn_layers: 0
  attention: none
  de_normalization: none
  vertex_filter: none
  displacement: normal
  step_bound_voxels: [0.5, 0.4, 0.3]
  normal_profile_voxels: [-2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0]
  profile_image: true
  # An inward step at most this share of the distance to the opposite wall, per stage: the second
  # stage's 0.05 keeps the pre-operative UPJ (0.15 there narrowed it to 0.85 of the exact radius).
  wall_step_fraction: [0.15, 0.05, 0.15]
  max_face_turn_deg: 60.0
  # No edge sharper than 120 degrees after a step (`kidmesh mesh` refuses folds over 150).
  max_edge_fold_deg: 120.0
loss:
  chamfer: 0.0
  laplacian: 0.0
  normal: 0.0
  edge: 0.0
  area: 0.0
  seal: 0.0
  surface_distance: 1.0
  sample_normal: 0.05
  displacement_laplacian: 1.0
  edge_stretch: 0.1
  surface_distance_mode: point_to_plane
  huber_voxels: 0.1
  mesh_samples: 4000
  target_samples: 30000
  radius_weight_power: 0.0
train:
  steps: 6000
  # stage 1 only (the second; the first comes from --init-from), then the third
  stage_steps: [0, 1000, 2000]
  stage_learning_rates: [1.0e-3, 5.0e-4, 3.0e-4]
  batch_size: 2
  seed: 1
  threads: 1
  checkpoint_every: 100
  validate_every: 1000
  log_every: 10
  max_val_cases: 64
  stage_cache_copies: 4
  rotation_deg: 15.0
  scale_range: [0.9, 1.1]
  noise_sigma: 0.01
  elastic_grid: 8
  elastic_magnitude_mm: 2.0
  shift_mm: 3.0
