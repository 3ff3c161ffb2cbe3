"""Gap bridging of the segmentation surface: a tube broken by a sub-voxel stenosis is joined
along the image's bright path; a dark gap or a distant piece is not."""
from __future__ import annotations

import numpy as np
import torch
from scipy import ndimage

from kidmesh.start_mesh.gap_bridging import bridge_gaps, elongation, main_component
from kidmesh.start_mesh.segmentation_surface import segmentation_surface

SIZE = 48


def _broken_system(gap_brightness: float, gap=(27, 31)):
    """A blob with a tube two voxels wide along axis 0 leaving it; the tube's segmentation is
    missing over `gap` (axis-0 indices), where the image shows it with `gap_brightness`."""
    g = np.arange(SIZE, dtype=float)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    blob = ((x - 14) / 8) ** 2 + ((y - 24) / 7) ** 2 + ((z - 24) / 6) ** 2 <= 1
    tube = (x >= 14) & (x <= 44) & (y >= 24) & (y <= 25) & (z >= 24) & (z <= 25)
    rng = np.random.default_rng(0)
    image = 0.3 * rng.standard_normal((SIZE,) * 3)
    image[blob | tube] = 5.0
    seg = blob | tube
    in_gap = tube & (x >= gap[0]) & (x <= gap[1])
    seg[in_gap] = False
    image[in_gap] = gap_brightness
    return seg, image, blob | tube


def test_a_bright_gap_is_joined_and_the_surface_reaches_the_tube_end():
    seg, image, whole = _broken_system(gap_brightness=2.0)
    joined, n = bridge_gaps(seg, image)
    assert n == 1
    assert joined[seg].all() and joined[40, 24, 24]                 # the body and the piece beyond
    assert ndimage.label(joined, structure=np.ones((3, 3, 3)))[1] == 1
    gap = whole & ~seg
    for x in range(27, 32):          # a tube two voxels wide through every slice of the gap, at the tube
        assert joined[x, 22:28, 22:28].sum() >= 4 and joined[x].sum() == joined[x, 22:28, 22:28].sum()
    assert (joined & ~whole).sum() <= 2 * gap.sum()
    probability = torch.as_tensor(seg, dtype=torch.float32)
    v, _ = segmentation_surface(probability, 400, torch.as_tensor(image), bridge_voxels=8.0)
    index = (v.double().numpy() + 1.0) * (SIZE - 1) / 2.0
    assert index[:, 0].max() > 42.0                 # down to the tube's end at 44
    v, _ = segmentation_surface(probability, 400, torch.as_tensor(image), bridge_voxels=0.0)
    assert (v.double().numpy()[:, 0].max() + 1.0) * (SIZE - 1) / 2.0 < 28.0   # without: stops at the gap


def test_a_dark_gap_or_a_distant_piece_is_not_joined():
    seg, image, _ = _broken_system(gap_brightness=-0.5)
    joined, n = bridge_gaps(seg, image)
    assert n == 0 and joined[40, 24, 24] == 0
    seg, image, _ = _broken_system(gap_brightness=2.0, gap=(24, 36))      # 13 voxels: beyond reach
    joined, n = bridge_gaps(seg, image, max_gap_voxels=8.0)
    assert n == 0 and joined[40, 24, 24] == 0


def test_a_compact_bright_blob_beside_the_system_is_not_joined():
    seg, image, _ = _broken_system(gap_brightness=2.0, gap=(27, 48))   # the tube beyond 26 is gone
    g = np.arange(SIZE)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    blob = (x - 34) ** 2 + (y - 24) ** 2 + (z - 25) ** 2 <= 9          # 5 voxels beyond the tube's end
    seg, image = seg | blob, np.where(blob, 5.0, image)
    assert elongation(blob) < 1.2 and elongation(_broken_system(2.0)[2] & (x > 30)) > 5
    joined, n = bridge_gaps(seg, image)
    assert n == 0 and not joined[blob].any()


def test_a_piece_touching_the_body_by_an_edge_only_is_joined_by_faces(monkeypatch):
    """A tube meeting the blob by one edge (26- but not 6-connected): marching cubes would split the
    surface there and keep the blob alone; the join makes the solid face-connected, dark or not."""
    g = np.arange(SIZE)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    blob = (x >= 10) & (x <= 20) & (y >= 18) & (y <= 28) & (z >= 18) & (z <= 28)
    tube = (x >= 21) & (x <= 40) & (y >= 29) & (y <= 30) & (z >= 20) & (z <= 21)   # starts one step off in y
    seg = blob | tube
    assert ndimage.label(seg, structure=np.ones((3, 3, 3)))[1] == 1 and ndimage.label(seg)[1] == 2
    image = np.where(seg, 5.0, -1.0)                  # the corner between them is dark
    joined, n = bridge_gaps(seg, image)
    assert n == 1 and joined[seg].all() and ndimage.label(joined)[1] == 1
    assert (joined & ~seg).sum() <= 16
    v, _ = segmentation_surface(torch.as_tensor(seg, dtype=torch.float32), 400, torch.as_tensor(image),
                                bridge_voxels=8.0)
    assert (v.double().numpy()[:, 0].max() + 1.0) * (SIZE - 1) / 2.0 > 38.0      # the surface reaches the tube's end
    import kidmesh.start_mesh.gap_bridging as bridge

    monkeypatch.setattr(bridge, "MIN_TOUCHING_VOXELS", 100)       # a smaller piece stays as it is
    joined, n = bridge_gaps(seg, image)
    assert n == 0 and (joined == seg).all()


def test_a_cyst_larger_than_the_system_is_not_taken_for_it():
    """A ball larger than the system (a pelvis with a long ureter) is a cyst: the system is the
    main component and the ball is not joined; a ball with no tube of half its size stays main."""
    g = np.arange(SIZE)
    x, y, z = np.meshgrid(g, g, g, indexing="ij")
    cyst = (x - 10) ** 2 + (y - 10) ** 2 + (z - 10) ** 2 <= 36                     # 925 voxels
    pelvis = ((x - 30) / 5) ** 2 + ((y - 30) / 4) ** 2 + ((z - 14) / 4) ** 2 <= 1
    ureter = (x >= 29) & (x <= 31) & (y >= 29) & (y <= 31) & (z >= 14) & (z <= 46)
    system = pelvis | ureter
    assert cyst.sum() > system.sum() > cyst.sum() / 2 and elongation(cyst) < 1.1 and elongation(system) > 2
    seg = cyst | system
    image = np.where(seg, 5.0, 2.0)                   # a bright background: any gap would pass the path test
    joined, _ = bridge_gaps(seg, image, max_gap_voxels=32.0)
    assert (joined == system).all()
    assert (main_component(seg) == system).all()
    short = system & (z <= 20)                        # a tube of less than half the ball's size
    assert (main_component(cyst | short) == cyst).all()
