"""The deformation's starting mesh, from the U-Net's segmentation (no learning here).

`gap_bridging` joins pieces of a segmentation that a sub-voxel lumen split; `segmentation_surface`
makes a closed genus-0 start surface from the segmentation; `template_placement` places the
template on the segmentation's moments.
"""
