import numpy as np
import pytest

from kidmesh import metrics as M
from kidmesh.classical import (ball, classical_reconstruct, classical_reconstruct_with_info,
                              threshold_segmentation, voxel_mask_to_surface)
from kidmesh.volume_io import Volume
from foundation.errors import ComputationError, InputError
from foundation.surface_validity import check_surface

CENTRE = np.array([12.0, -30.0, 45.0])     # world RAS mm of the synthetic "pelvis"
AXES = np.array([14.0, 10.0, 8.0])         # its semi-axes (mm)


def _inside_ellipsoid(xyz, centre=CENTRE, axes=AXES):
    return (((xyz - centre) / axes) ** 2).sum(-1) <= 1.0


def _inside_tube(xyz, radius=2.5, length=25.0):
    """A 'ureter' leaving the ellipsoid downwards (-S), radius 2.5 mm."""
    d = xyz - (CENTRE - [0, 0, AXES[2] - 2.0])
    return (d[..., 0] ** 2 + d[..., 1] ** 2 <= radius ** 2) & (d[..., 2] <= 0) & (d[..., 2] >= -length)


def synthetic_volume(shape=(72, 72, 72), affine=None, noise=30.0, seed=0, distractor=True, tube_radius=2.5):
    """A T2-like volume: urine 1000 (ellipsoid + tube), parenchyma 400 around it, background 100,
    a bright 'spinal canal' running through the field of view, partial volume (3^3 supersampling),
    Gaussian noise."""
    if affine is None:
        affine = np.eye(4)
        affine[:3, 3] = CENTRE - (np.asarray(shape) - 1) / 2.0
    sub = 3
    offs = (np.arange(sub) + 0.5) / sub - 0.5
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), axis=-1).astype(np.float64)
    image = np.zeros(shape)
    for ox in offs:
        for oy in offs:
            for oz in offs:
                p = ijk + [ox, oy, oz]
                xyz = p @ affine[:3, :3].T + affine[:3, 3]
                urine = _inside_ellipsoid(xyz) | _inside_tube(xyz, radius=tube_radius)
                tissue = _inside_ellipsoid(xyz, axes=AXES + 7.0)
                canal = ((xyz[..., 0] - CENTRE[0] - 24.0) ** 2 + (xyz[..., 1] - CENTRE[1] - 20.0) ** 2) <= 16.0
                value = np.where(urine, 1000.0, np.where(tissue, 400.0, 100.0))
                if distractor:
                    value = np.where(canal & ~tissue, 950.0, value)
                image += value
    image /= sub ** 3
    image += np.random.default_rng(seed).normal(0.0, noise, shape)
    return Volume(image.astype(np.float32), affine)


def _distance_to_truth(v):
    """Approximate distance (mm) of points to the analytic ellipsoid (radial scaling; exact on a sphere,
    within ~15 % of the distance for these axes), for points away from the tube."""
    q = (v - CENTRE) / AXES
    r = np.linalg.norm(q, axis=1)
    return np.abs(r - 1.0) * np.linalg.norm((v - CENTRE) / np.maximum(r, 1e-9)[:, None], axis=1)


def test_ball_structuring_element():
    b = ball(1.0, np.ones(3))
    assert b.shape == (3, 3, 3) and b.sum() == 7          # the 6-neighbour cross + centre
    assert ball(2.0, np.ones(3)).sum() == 33              # lattice points within radius 2
    aniso = ball(2.0, np.array([1.0, 1.0, 2.0]))
    assert aniso.shape == (5, 5, 3)


def test_voxel_mask_to_surface_ball_on_oblique_anisotropic_grid():
    # a 10 mm ball sampled on a rotated grid with 0.8 x 1.0 x 1.2 mm voxels
    angle = 0.4
    rot = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    affine = np.eye(4)
    affine[:3, :3] = rot @ np.diag([0.8, 1.0, 1.2])
    shape = np.array([40, 32, 28])
    affine[:3, 3] = CENTRE - affine[:3, :3] @ ((shape - 1) / 2.0)
    ijk = np.stack(np.meshgrid(*[np.arange(n) for n in shape], indexing="ij"), -1).reshape(-1, 3)
    xyz = ijk @ affine[:3, :3].T + affine[:3, 3]
    mask = (np.linalg.norm(xyz - CENTRE, axis=1) <= 10.0).reshape(tuple(shape))
    v, f, info = voxel_mask_to_surface(mask, affine)
    rep = check_surface(v, f)
    assert rep.simulation_ready, rep.reasons
    assert info["orientation_flipped"] in (True, False) and rep.outward
    # smoothing a binary ball shrinks it slightly (curvature); within 4 % of the volume, 0.3 mm of radius
    assert rep.volume == pytest.approx(4 / 3 * np.pi * 1000, rel=0.04)
    r = np.linalg.norm(v - CENTRE, axis=1)
    assert abs(r.mean() - 10.0) < 0.3 and r.std() < 0.3
    centroid = M.sample_surface(v, f, 20_000)[0].mean(axis=0)
    np.testing.assert_allclose(centroid, CENTRE, atol=0.1)  # world mapping through the affine


def test_voxel_mask_to_surface_keeps_largest_and_closes_at_the_border():
    mask = np.zeros((30, 30, 30), bool)
    mask[:12, 5:20, 5:20] = True                            # touches the grid border at i = 0
    mask[20:24, 20:24, 20:24] = True                        # a small separate blob
    v, f, info = voxel_mask_to_surface(mask, np.eye(4))
    rep = check_surface(v, f)
    assert rep.watertight and rep.n_components == 1 and rep.outward
    assert v[:, 0].min() < 0.0 < v[:, 0].max() < 12.0       # closed just beyond the border voxel
    _, _, all_info = voxel_mask_to_surface(mask, np.eye(4), keep="all", check=False)
    assert all_info["dropped_surface_components"] == 1      # recorded, not silent


def test_voxel_mask_to_surface_errors():
    with pytest.raises(InputError, match="3-D"):
        voxel_mask_to_surface(np.ones((4, 4)), np.eye(4))
    with pytest.raises(ComputationError, match="empty"):
        voxel_mask_to_surface(np.zeros((8, 8, 8)), np.eye(4))
    thin = np.zeros((20, 20, 20), bool)
    thin[10, 5:15, 5:15] = True                             # one voxel thick: opening removes it
    with pytest.raises(ComputationError, match="opening"):
        voxel_mask_to_surface(thin, np.eye(4))
    with pytest.raises(InputError, match="affine"):
        voxel_mask_to_surface(np.ones((4, 4, 4)), np.zeros((4, 4)))


def test_threshold_segmentation_prefers_the_central_structure():
    rng = np.random.default_rng(1)
    a = rng.normal(0.0, 0.3, (48, 48, 48)).astype(np.float32)
    g = np.stack(np.meshgrid(*[np.arange(48)] * 3, indexing="ij"), -1)
    central = np.linalg.norm(g - 23.5, axis=-1) <= 6
    big = (np.abs(g[..., 0] - 6) <= 3) & (np.abs(g[..., 1] - 6) <= 3)   # larger bright bar at the edge
    a[central | big] += 5.0
    region, record = threshold_segmentation(a)
    assert M.dice(region, central) > 0.95
    assert not (region & big).any()
    assert 2.0 < record["threshold"] < 3.0                  # half-way between 0 and 5


def test_threshold_segmentation_splits_a_small_pool_out_of_the_whole_kidney():
    # a 60 mL-like moderately bright "kidney" holding a small, much brighter "pelvis" off-centre:
    # three-class Otsu puts the whole kidney in the bright class; the split test must find the pool
    rng = np.random.default_rng(2)
    a = rng.normal(0.0, 0.3, (64, 64, 64)).astype(np.float32)
    g = np.stack(np.meshgrid(*[np.arange(64)] * 3, indexing="ij"), -1)
    kidney = (((g - 31.5) / [20.0, 12.0, 14.0]) ** 2).sum(-1) <= 1
    pool = np.linalg.norm(g - [36.0, 31.5, 31.5], axis=-1) <= 4
    a[kidney] += 2.5
    a[pool] += 3.5
    region, record = threshold_segmentation(a)
    assert len(record["splits"]) >= 1
    assert M.dice(region, pool) > 0.9
    unsplit, _ = threshold_segmentation(a, max_splits=0)
    assert M.dice(unsplit, pool) < 0.3                       # what the rule fixes


def test_classical_reconstruct_synthetic_volume_given_centre():
    vol = synthetic_volume()
    v, f, info = classical_reconstruct_with_info(vol, spacing_mm=1.0, size=64, center_mm=CENTRE)
    rep = check_surface(v, f)
    assert rep.simulation_ready, rep.reasons
    assert info["surface"]["simulation_ready"] and info["crop"]["located_automatically"] is False
    body = v[v[:, 2] > CENTRE[2] - AXES[2] + 3.0]           # away from the tube
    assert np.median(_distance_to_truth(body)) < 0.4
    # the tube (radius 2.5 mm, 25 mm long) is kept: the surface reaches ~CENTRE_z - 6 - 25
    assert v[:, 2].min() == pytest.approx(CENTRE[2] - AXES[2] + 2.0 - 25.0, abs=1.5)
    # volume: ellipsoid + tube (within 8 %: partial volume, smoothing, noise)
    expected = 4 / 3 * np.pi * AXES.prod() + np.pi * 2.5 ** 2 * 23.0
    assert rep.volume == pytest.approx(expected, rel=0.08)
    assert set(info["seconds"]) == {"preprocess", "segmentation", "postprocessing", "total"}


def test_classical_reconstruct_locates_automatically_and_maps_lps_grids():
    # the same scene sampled on an LPS-ordered grid (first two axes flipped): world output identical
    shape = np.array([72, 72, 72])
    lps = np.diag([-1.0, -1.0, 1.0, 1.0])
    lps[:3, 3] = CENTRE - lps[:3, :3] @ ((shape - 1) / 2.0)
    v, f = classical_reconstruct(synthetic_volume(affine=lps, seed=2), spacing_mm=1.0, size=64)
    assert check_surface(v, f).simulation_ready
    body = v[v[:, 2] > CENTRE[2] - AXES[2] + 3.0]
    assert np.median(_distance_to_truth(body)) < 0.4


def test_voxel_mask_to_surface_on_a_real_anisotropic_lps_segmentation(shared_data):
    """TotalSegmentator's MR example (3 mm voxels, LPS on disk): the right kidney (label 2)."""
    from kidmesh.volume_io import read_mask

    m = read_mask(shared_data / "totalsegmentator" / "example_seg_mr.nii.gz", label=2)
    v, f, info = voxel_mask_to_surface(m.data, m.affine)
    rep = check_surface(v, f)
    assert rep.simulation_ready, rep.reasons
    voxel_volume = m.data.sum() * np.prod(m.spacing_mm)
    # opening and smoothing of a 3 mm staircase lose a thin outer layer: within 10 % of the voxel count
    assert rep.volume == pytest.approx(voxel_volume, rel=0.10)
    assert v[:, 0].mean() > 0                                  # RAS: the right kidney has x > 0
    inside = M.rasterize(v, f, m.data.shape, m.affine)
    assert M.dice(inside, m.data) > 0.9


def test_default_keeps_a_thin_ureter_that_the_papers_opening_erases():
    # a 2.4 mm wide tube on 1 mm voxels (like a narrow ureter): a 1 mm ball opening cuts it
    vol = synthetic_volume(shape=(64, 64, 64), tube_radius=1.2, noise=20.0, distractor=False)
    tube_end = CENTRE[2] - AXES[2] + 2.0 - 25.0
    v, f, info = classical_reconstruct_with_info(vol, size=64, center_mm=CENTRE)
    assert info["postprocessing"]["parameters"]["opening_mm"] == 0.0
    assert v[:, 2].min() < tube_end + 2.0                     # reaches the end of the tube
    assert check_surface(v, f).simulation_ready
    vp, fp, _ = classical_reconstruct_with_info(vol, size=64, center_mm=CENTRE, opening_mm=1.0)
    assert vp[:, 2].min() > tube_end + 10.0                   # tube gone, or cut off near the pelvis


def _junction_image(thread: float):
    """Pelvis (a 9^3 block at urine level 1.0) in parenchyma (0.4), a ureter (a 3x3 bar, 1.0)
    in fat (0.0) two voxels below it, joined by a one-voxel thread of intensity `thread`."""
    from scipy import ndimage

    a = np.zeros((30, 30, 40))
    a[5:25, 5:25, 18:36] = 0.4
    a[10:19, 10:19, 22:31] = 1.0
    a[13:16, 13:16, 2:20] = 1.0
    a[14, 14, 20:22] = thread
    level, low = 0.7, 0.5           # half-way against parenchyma, and against fat
    pelvis = ndimage.label(a > level)[0]
    return a, pelvis == pelvis[14, 14, 26], level, low


def test_a_subvoxel_junction_is_bridged_back():
    from kidmesh.classical import bridge_thin_junctions

    a, pelvis, level, low = _junction_image(thread=0.6)   # partial volume: below level, above low
    assert not pelvis[14, 14, 10]                          # the threshold lost the ureter
    joined, records = bridge_thin_junctions(a, pelvis, level, low)
    assert joined[14, 14, 10] and joined[14, 14, 21]       # ureter and thread are back
    assert records == [{"component_voxels": 162, "gap_voxels": 2, "attached": True, "path_voxels": 4}]
    # the thread is thickened by its 6-neighbours above `low` only: the parenchyma stays out
    assert not joined[12, 12, 26 - 5] and joined.sum() - pelvis.sum() - 162 <= 2 * 7


def test_a_gap_of_dark_fat_is_not_bridged():
    from kidmesh.classical import bridge_thin_junctions

    a, pelvis, level, low = _junction_image(thread=0.1)   # a real gap: below `low`
    joined, records = bridge_thin_junctions(a, pelvis, level, low)
    assert np.array_equal(joined, pelvis) and records == []
