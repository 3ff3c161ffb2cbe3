"""The synthetic MRU phantom: a cohort of hydronephrotic kidneys with exact truth.

`cohort` draws patients and writes them (images, masks, exact surfaces, patients sheet);
`anatomy` builds each collecting system and its surroundings as signed-distance fields;
`image` turns the tissues into a T2-weighted MRU volume.
"""
