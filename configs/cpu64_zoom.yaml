# The CPU configuration with two crops (`zoom: true`, ours; kidmesh/second_crop.py): the FEM segments
# the 64^3 crop at 2 mm (128 mm field of view), then the mesh is predicted on a second 64^3 crop
# framing that segmentation so that it spans 3/4 of the crop (0.8-2 mm voxels). The template is
# placed on the FEM's segmentation of that second crop. Trained on a 1 mm cohort (the first crop
# is resampled from it), fine-tuned from the placed-template run:
#   kidmesh phantom --out data/phantom_cohort_1mm --patients 160 --seed 1
#   kidmesh train --data data/phantom_cohort_1mm --out runs/cpu64_zoom --config configs/cpu64_zoom.yaml \
#       --init-from runs/cpu64_placed/best.pt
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
