"""Domain-randomised synthesis: whole-abdomen label scenes and MRU-like images drawn from them.

`labels` names the tissue classes; `scene` draws a patient's abdomen as a label volume around
the phantom's collecting system (`kidmesh.phantom.anatomy`); `appearance` turns a label volume
into an image with random intensities per label, resolution, slice thickness, orientation,
bias, noise and field of view (the approach of SynthSeg, Billot et al., Medical Image
Analysis 2023). Training draws a new image from the same labels at every step.
"""
