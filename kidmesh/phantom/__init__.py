"""The synthetic MRU phantom: a cohort of hydronephrotic kidneys with exact truth.

`cohort` draws patients and writes them (images, masks, exact surfaces, patients sheet);
`anatomy` builds each collecting system and its surroundings from the signed-distance
`shapes`, placed along the centrelines and rotations of `curves`; the hubmap family takes its
layout from `reference_layouts`; `true_surface` extracts the exact surface of a shape;
`image` turns the tissues into a T2-weighted MRU volume.
"""
