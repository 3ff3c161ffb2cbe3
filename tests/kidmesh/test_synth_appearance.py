"""Random MRU-like images from label volumes: draws, intensities, partial volume, geometry, files."""
from __future__ import annotations

import dataclasses
import json

import nibabel as nib
import numpy as np
import pytest

from foundation.errors import InputError
from kidmesh.synth import appearance as ap
from kidmesh.synth.acquisition import AXIS_CODES, MAX_FOV_CUT, AcquisitionGeometry, profile_weights
from kidmesh.synth.labels import INDEX, KIND, LABELS, URINE
from kidmesh.volume_io import read_volume


def _grid(n: int, spacing: float = 1.0, origin=(0.0, 0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """(affine, world points (n, n, n, 3)) of an isotropic RAS grid."""
    affine = np.diag([spacing, spacing, spacing, 1.0])
    affine[:3, 3] = origin
    idx = np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), axis=-1).astype(np.float64)
    return affine, idx * spacing + np.asarray(origin)


def _urine_from_sdf(labels: np.ndarray, sdf: np.ndarray, spacing: float) -> np.ndarray:
    """Paint URINE where the linear partial-volume ramp of `sdf` (mm) is >= 0.5; -> the fraction."""
    fraction = np.clip(0.5 - sdf / spacing, 0.0, 1.0).astype(np.float32)
    labels[fraction >= 0.5] = URINE
    return fraction


def _clean(appearance: ap.Appearance, **geometry) -> ap.Appearance:
    """`appearance` without noise, bias, gamma, texture, spread, cuts or lattice shift (unless given)."""
    geo = dataclasses.replace(appearance.geometry, **{"tilt_deg": 0.0, "grid_shift": (0.0, 0.0, 0.0),
                                                      "fov_cuts": (), **geometry})
    return dataclasses.replace(appearance, geometry=geo, snr=1e6, bias_amplitude=0.0, log_gamma=0.0, scale=1.0,
                               offset=0.0, texture_waves=(), label_texture=(0.0,) * len(LABELS),
                               label_spread=(0.0,) * len(LABELS))


def _base(seed: int = 0) -> ap.Appearance:
    return ap.draw_appearance(np.random.default_rng(seed))


def _with_means(appearance: ap.Appearance, **means: float) -> ap.Appearance:
    values = list(appearance.label_mean)
    for name, value in means.items():
        values[INDEX[name]] = value
    return dataclasses.replace(appearance, label_mean=tuple(values))


def _bright_centroid(volume) -> np.ndarray:
    """World centroid (mm) of the voxels above half the image's range, weighted by their contrast."""
    data = volume.data.astype(np.float64)
    background = np.median(data)
    weight = np.clip(data - background, 0.0, None)
    weight[weight < 0.5 * weight.max()] = 0.0
    ijk = np.argwhere(weight > 0)
    w = weight[weight > 0]
    return volume.index_to_world((ijk * w[:, None]).sum(axis=0) / w.sum())[0]


@pytest.fixture(scope="module")
def ball():
    """A urine ball of radius 6 mm at (3.3, -4.6, 5.2) mm in soft tissue, 1 mm labels."""
    centre = np.array([3.3, -4.6, 5.2])
    affine, world = _grid(72, 1.0, origin=(-36.0, -36.0, -36.0))
    labels = np.full(world.shape[:3], INDEX["soft_tissue"], dtype=np.uint8)
    fraction = _urine_from_sdf(labels, np.linalg.norm(world - centre, axis=-1) - 6.0, 1.0)
    return labels, fraction, affine, centre


# --------------------------------------------------------------------------- draws

def test_draws_are_deterministic(ball):
    labels, fraction, affine, _ = ball
    first = ap.draw_appearance(np.random.default_rng(5))
    assert first == ap.draw_appearance(np.random.default_rng(5))
    assert first != ap.draw_appearance(np.random.default_rng(6))
    a = ap.acquire(labels, fraction, affine, first, np.random.default_rng(9))
    b = ap.acquire(labels, fraction, affine, first, np.random.default_rng(9))
    assert np.array_equal(a.data, b.data) and np.array_equal(a.affine, b.affine)
    assert a.data.dtype == np.float32 and a.path is None


def _assert_inside(appearance: ap.Appearance, s: ap.AppearanceSettings) -> None:
    for k, name in enumerate(LABELS):
        mean = appearance.label_mean[k]
        if name == "urine":
            bands = s.urine_mean
        elif name == "blood":
            bands = s.blood_bright_mean if appearance.blood_bright else s.blood_dark_mean
        else:
            kind = next(kind for kind, names in KIND.items() if name in names)
            bands = getattr(s, f"{kind}_mean")
        assert ap.in_bands(mean, bands), (name, mean, bands)
        assert ap.in_bands(appearance.label_spread[k], s.spread)
        assert appearance.label_texture[k] == 0.0 or ap.in_bands(abs(appearance.label_texture[k]), s.texture_amplitude)
    for kx, ky, kz, _ in appearance.texture_waves:
        assert ap.in_bands(2 * np.pi / np.linalg.norm([kx, ky, kz]), s.texture_wavelength_mm)
    for kx, ky, kz, _ in appearance.bias_waves:
        assert ap.in_bands(2 * np.pi / np.linalg.norm([kx, ky, kz]), s.bias_wavelength_mm)
    g = appearance.geometry
    assert ap.in_bands(g.in_plane_mm, s.in_plane_mm) and ap.in_bands(g.slice_mm, s.slice_mm)
    assert ap.in_bands(g.fwhm_mm / g.in_plane_mm, s.fwhm_factor)
    assert ap.in_bands(g.slab_sigma_mm / g.slice_mm, s.slab_sigma_factor)
    assert g.tilt_deg == 0.0 or ap.in_bands(g.tilt_deg, s.tilt_deg)
    assert all(-0.5 <= v <= 0.5 for v in g.grid_shift)
    assert len(g.fov_cuts) <= 2 and len({a for a, _, _ in g.fov_cuts}) == len(g.fov_cuts)
    assert all(ap.in_bands(f, s.fov_cut_fraction) and f <= MAX_FOV_CUT for _, _, f in g.fov_cuts)
    for name in ("bias_amplitude", "snr", "log_gamma", "scale", "offset"):
        assert ap.in_bands(getattr(appearance, name), getattr(s, name)), name


@pytest.mark.parametrize("settings", [ap.TRAINING_APPEARANCE, ap.STRESS_APPEARANCE], ids=["training", "stress"])
def test_every_drawn_value_lies_inside_its_settings(settings):
    rng = np.random.default_rng(11)
    draws = [ap.draw_appearance(rng, settings) for _ in range(300)]
    for appearance in draws:
        _assert_inside(appearance, settings)
    assert {d.geometry.orientation for d in draws} == {"axial", "coronal", "sagittal"}
    assert {len(d.geometry.fov_cuts) for d in draws} == {0, 1, 2}
    assert any(d.geometry.tilt_deg > 0 for d in draws) and any(d.geometry.tilt_deg == 0 for d in draws)
    assert any(d.blood_bright for d in draws) and not all(d.blood_bright for d in draws)


def test_urine_bright_on_average_yet_other_fluids_and_fat_sometimes_as_bright():
    rng = np.random.default_rng(2)
    draws = [ap.draw_appearance(rng) for _ in range(500)]
    mean = np.array([d.label_mean for d in draws])
    tissue = [INDEX[n] for n in KIND["tissue"]]
    assert mean[:, URINE].mean() > mean[:, tissue].mean() + 0.4
    assert (mean[:, URINE] > mean[:, tissue].max(axis=1)).all()
    others = [INDEX[n] for n in KIND["fluid"] if n != "urine"]
    as_bright = (mean[:, others] >= mean[:, [URINE]]).any(axis=1)
    assert 0.2 < as_bright.mean() < 0.95
    for name in ("gallbladder", "bowel_fluid", "csf", "cyst", "subcutaneous_fat"):
        assert (mean[:, INDEX[name]] >= mean[:, URINE]).any(), name
    assert (mean[:, INDEX["bowel_gas"]] < 0.1).all() and (mean[:, INDEX["air"]] < 0.1).all()


def test_free_contrast_draws_any_intensity_but_keeps_air_dark_and_the_others_unchanged():
    free = dataclasses.replace(ap.TRAINING_APPEARANCE, free_contrast_probability=0.5)
    rng = np.random.default_rng(5)
    mean = np.array([ap.draw_appearance(rng, free).label_mean for _ in range(400)])
    tissue = [INDEX[n] for n in KIND["tissue"]]
    darker = mean[:, URINE] < mean[:, tissue].max(axis=1)      # never so in a urogram's draws
    assert 0.25 < darker.mean() < 0.75 and mean[:, URINE].min() < 0.1
    assert (mean[:, INDEX["air"]] < 0.1).all() and (mean[:, INDEX["bowel_gas"]] < 0.1).all()
    # a probability of 0 takes nothing from the generator: the draws are the training settings' own
    a, b = np.random.default_rng(9), np.random.default_rng(9)
    off = dataclasses.replace(ap.TRAINING_APPEARANCE, free_contrast_probability=0.0)
    for _ in range(5):
        assert ap.draw_appearance(a, off).to_json() == ap.draw_appearance(b).to_json()
    assert a.random() == b.random()


def test_urine_brighter_than_tissue_in_the_acquired_images():
    affine, world = _grid(40, 2.0, origin=(-40.0, -40.0, -40.0))
    labels = np.full(world.shape[:3], INDEX["muscle"], dtype=np.uint8)
    fraction = _urine_from_sdf(labels, np.abs(world[..., 0]) - 12.0, 2.0)
    rng = np.random.default_rng(4)
    contrast = []
    for _ in range(12):
        appearance = ap.draw_appearance(rng)
        volume = ap.acquire(labels, fraction, affine, appearance, rng, region_mm=(np.full(3, -30.0), np.full(3, 30.0)))
        x = volume.index_to_world(np.argwhere(np.ones(volume.shape, bool)))[:, 0].reshape(volume.shape)
        urine, muscle = volume.data[np.abs(x) < 6], volume.data[np.abs(x) > 20]
        contrast.append((np.median(urine) - np.median(muscle)) / (np.median(urine) + np.median(muscle)))
    assert np.mean(contrast) > 0.2 and min(contrast) > 0


def test_stress_and_training_settings_are_disjoint_where_documented():
    train, stress = ap.TRAINING_APPEARANCE, ap.STRESS_APPEARANCE
    for name in ap.HELD_OUT:
        assert not ap.bands_overlap(getattr(train, name), getattr(stress, name)), name
    rng = np.random.default_rng(1)
    for _ in range(200):
        d = ap.draw_appearance(rng, stress)
        g = d.geometry
        assert not ap.in_bands(g.slice_mm, train.slice_mm) and not ap.in_bands(g.in_plane_mm, train.in_plane_mm)
        assert not ap.in_bands(d.snr, train.snr) and not ap.in_bands(d.label_mean[URINE], train.urine_mean)
    assert train != stress


@pytest.mark.parametrize("change", [
    {"snr": ((12.0, 5.0),)}, {"slice_mm": ((1.0, 3.0), (2.0, 6.0))}, {"urine_mean": ((0.5, 1.5),)},
    {"fov_cut_fraction": ((0.0, 0.45),)}, {"tilt_probability": 1.5}, {"orientation_probabilities": (0.5, 0.5, 0.5)},
    {"in_plane_mm": ()}, {"scale": "large"}, {"log_gamma_sd": -1.0}, {"tilt_deg": ((0.0, 50.0),)}])
def test_bad_settings_are_refused(change):
    with pytest.raises(InputError):
        dataclasses.replace(ap.TRAINING_APPEARANCE, **change)


def test_appearance_json_round_trip():
    appearance = ap.draw_appearance(np.random.default_rng(8), ap.STRESS_APPEARANCE)
    record = json.loads(json.dumps(appearance.to_json()))
    assert ap.Appearance.from_json(record) == appearance
    with pytest.raises(InputError):
        ap.Appearance.from_json({"labels": {}})


# --------------------------------------------------------------------------- image

def test_partial_volume_voxels_mix_urine_with_the_tissue_they_border():
    affine, world = _grid(24, 1.0)
    labels = np.full(world.shape[:3], INDEX["visceral_fat"], dtype=np.uint8)
    labels[:, :, 16:] = INDEX["liver"]
    fraction = _urine_from_sdf(labels, np.abs(world[..., 0] - 11.7) - 3.0, 1.0)
    appearance = _with_means(_clean(_base()), urine=0.9, visceral_fat=0.3, liver=0.1)
    image = ap.label_space_image(labels, fraction, affine, appearance, np.random.default_rng(0))
    f = fraction[:, 5, 5]
    partial = (f > 0) & (f < 1)
    assert partial.sum() == 2
    assert np.allclose(image[partial, 5, 5], f[partial] * 0.9 + (1 - f[partial]) * 0.3, atol=1e-6)
    assert np.allclose(image[partial, 5, 20], f[partial] * 0.9 + (1 - f[partial]) * 0.1, atol=1e-6)
    assert np.allclose(image[f == 1, 5, 5], 0.9) and np.allclose(image[f == 0, 5, 5], 0.3)
    again = ap.label_space_image(np.asfortranarray(labels), np.asfortranarray(fraction), affine, appearance,
                                 np.random.default_rng(0))
    assert np.array_equal(again, image)                  # any memory layout


def test_a_thin_tube_loses_contrast_across_thick_slices_but_not_along_its_axis():
    spacing = 0.5
    affine, world = _grid(80, spacing, origin=(-20.0, -20.0, -20.0))
    base = _with_means(_clean(_base()), urine=1.0, soft_tissue=0.2)
    peak = {}
    for along in (0, 2):                 # the tube's axis: R (across axial slices) or S (along them)
        labels = np.full(world.shape[:3], INDEX["soft_tissue"], dtype=np.uint8)
        others = [a for a in range(3) if a != along]
        radius = np.linalg.norm(world[..., others] - 0.3, axis=-1)
        fraction = _urine_from_sdf(labels, radius - 1.0, spacing)
        for thickness in (1.0, 5.0):
            g = dict(orientation="axial", in_plane_mm=1.0, fwhm_mm=1.0, slice_mm=thickness, slab_sigma_mm=0.2)
            volume = ap.acquire(labels, fraction, affine, _clean(base, **g), np.random.default_rng(0),
                                region_mm=(np.full(3, -12.0), np.full(3, 12.0)))
            peak[along, thickness] = volume.data.max() - 0.2
    assert peak[2, 5.0] > 0.9 * peak[2, 1.0]         # thick slices along the tube: little loss
    assert peak[0, 5.0] < 0.6 * peak[0, 1.0]         # across it: the slab averages the tube away
    assert peak[0, 5.0] > 0.15                       # ... yet it stays a faint bright line


def test_slab_profile_weights():
    box = profile_weights(4.0, 1e-4)
    assert np.isclose(box.sum(), 1.0) and np.allclose(box[box > 1e-3], [0.125, 0.25, 0.25, 0.25, 0.125])
    gauss = profile_weights(0.0, 1.0)
    x = np.arange(len(gauss)) - len(gauss) // 2
    assert np.isclose((gauss * x ** 2).sum(), 1.0 + 1 / 12, rtol=0.02)


def test_noise_sigma_matches_the_snr_on_a_flat_region():
    affine, world = _grid(48, 2.0)
    labels = np.full(world.shape[:3], INDEX["air"], dtype=np.uint8)
    labels[:, :, 24:] = URINE
    fraction = (labels == URINE).astype(np.float32)
    geometry = dict(orientation="coronal", in_plane_mm=2.0, fwhm_mm=2.0, slice_mm=2.0, slab_sigma_mm=0.1)
    appearance = dataclasses.replace(_with_means(_clean(_base(), **geometry), urine=0.8, air=0.0), snr=10.0)
    volume = ap.acquire(labels, fraction, affine, appearance, np.random.default_rng(3))
    z = volume.index_to_world(np.c_[np.zeros(volume.shape[2]), np.zeros(volume.shape[2]), np.arange(volume.shape[2])])[:, 2]
    flat = volume.data[:, :, z > 56]
    sigma = 0.8 / 10.0
    assert np.isclose(flat.mean(), 0.8, rtol=0.01)
    assert np.isclose(flat.std(), sigma, rtol=0.05)
    background = volume.data[:, :, z < 36]                       # Rayleigh: mean sigma sqrt(pi / 2)
    assert np.isclose(background.mean(), sigma * np.sqrt(np.pi / 2), rtol=0.05)


def test_bias_gamma_scale_and_offset_change_the_image():
    labels = np.full((32, 32, 32), INDEX["liver"], dtype=np.uint8)
    affine = np.diag([2.0, 2.0, 2.0, 1.0])
    base = _with_means(_clean(_base()), liver=0.5)
    geometry = dict(orientation="axial", in_plane_mm=2.0, fwhm_mm=2.0, slice_mm=2.0)
    plain = ap.acquire(labels, None, affine, _clean(base, **geometry), np.random.default_rng(0))
    assert np.allclose(plain.data, 0.5, atol=1e-5)
    styled = dataclasses.replace(_clean(base, **geometry), log_gamma=np.log(2.0), scale=1000.0, offset=50.0)
    assert np.allclose(ap.acquire(labels, None, affine, styled, np.random.default_rng(0)).data, 300.0, rtol=1e-4)
    biased = dataclasses.replace(_clean(base, **geometry), bias_amplitude=0.6)
    data = ap.acquire(labels, None, affine, biased, np.random.default_rng(0)).data
    assert data.max() / data.min() > 1.2 and data.min() > 0.5 * np.exp(-0.6 * 1.5) - 1e-4


# --------------------------------------------------------------------------- geometry and files

OBLIQUE = [dict(orientation="axial"), dict(orientation="coronal"), dict(orientation="sagittal"),
           dict(orientation="coronal", tilt_deg=12.0, tilt_axis_deg=35.0),
           dict(orientation="axial", tilt_deg=15.0, tilt_axis_deg=200.0)]


@pytest.mark.parametrize("geometry", OBLIQUE, ids=lambda g: f"{g['orientation']}-{g.get('tilt_deg', 0)}")
def test_world_position_of_a_ball_is_kept(ball, geometry):
    labels, fraction, affine, centre = ball
    appearance = _with_means(_clean(_base(3)), urine=1.0, soft_tissue=0.3)
    appearance = _clean(appearance, in_plane_mm=1.3, fwhm_mm=1.3, slice_mm=4.0, slab_sigma_mm=0.3,
                        grid_shift=(0.3, -0.2, 0.4), **geometry)
    volume = ap.acquire(labels, fraction, affine, appearance, np.random.default_rng(0))
    assert np.allclose(volume.spacing_mm, appearance.geometry.spacing_mm())
    slice_axis = ("sagittal", "coronal", "axial").index(geometry["orientation"])
    normal = volume.affine[:3, slice_axis] / 4.0
    assert np.isclose(np.degrees(np.arccos(normal[slice_axis])), geometry.get("tilt_deg", 0.0), atol=1e-6)
    assert np.linalg.norm(_bright_centroid(volume) - centre) < 0.5


def test_write_acquisition_keeps_world_positions_in_every_orientation(ball, tmp_path):
    labels, fraction, affine, centre = ball
    appearance = _clean(_with_means(_base(4), urine=1.0, soft_tissue=0.3), **OBLIQUE[3], in_plane_mm=1.5,
                        fwhm_mm=1.5, slice_mm=3.0, slab_sigma_mm=0.2)
    volume = ap.acquire(labels, fraction, affine, appearance, np.random.default_rng(0))
    before = _bright_centroid(volume)
    assert len(AXIS_CODES) == 48 and len(set(AXIS_CODES)) == 48
    for codes in ("RAS", "LPS", "PIL", "ASL", "SLP", "irp"):
        path = tmp_path / f"{codes}.nii.gz"
        ap.write_acquisition(volume, path, codes)
        assert "".join(nib.aff2axcodes(nib.load(str(path)).affine)) == codes.upper()
        back = read_volume(path)
        assert np.allclose(back.affine, volume.affine, atol=1e-5)
        assert np.array_equal(back.data, volume.data)
        assert np.linalg.norm(_bright_centroid(back) - before) < 1e-4
        assert np.linalg.norm(_bright_centroid(back) - centre) < 1.5
    with pytest.raises(InputError):
        ap.write_acquisition(volume, tmp_path / "bad.nii.gz", "RRS")


def test_partial_field_of_view_cuts_at_most_the_documented_fraction(ball):
    labels, fraction, affine, _ = ball
    lo, hi = np.full(3, -30.0), np.full(3, 30.0)
    rng = np.random.default_rng(12)
    cut_seen = False
    for _ in range(12):
        appearance = ap.draw_appearance(rng)
        volume = ap.acquire(labels, fraction, affine, appearance, rng, region_mm=(lo, hi))
        v_lo, v_hi = volume.bounds_mm()
        spacing = volume.spacing_mm.max()
        for axis in range(3):
            cuts = [f for a, _, f in appearance.geometry.fov_cuts if a == axis]
            kept = (v_hi[axis] - v_lo[axis] + spacing) / (hi[axis] - lo[axis])
            assert kept >= 1.0 - MAX_FOV_CUT - 1e-6
            cut_seen |= bool(cuts) and cuts[0] > 0.1 and kept < 1.0 - 0.5 * cuts[0]
        centre = volume.world_to_index(np.zeros(3))[0]
        assert ((centre >= 0) & (centre <= np.asarray(volume.shape) - 1)).all()
    assert cut_seen


def test_region_and_inputs_are_checked(ball):
    labels, fraction, affine, _ = ball
    appearance = _base()
    rng = np.random.default_rng(0)
    with pytest.raises(InputError):
        ap.acquire(labels, fraction[:-1], affine, appearance, rng)
    with pytest.raises(InputError):
        ap.acquire(labels.astype(np.int16) + 40, fraction, affine, appearance, rng)
    with pytest.raises(InputError):
        ap.acquire(labels, fraction * 2, affine, appearance, rng)
    with pytest.raises(InputError):
        ap.acquire(labels, fraction, affine, appearance, rng, region_mm=(np.full(3, 100.0), np.full(3, 120.0)))
    with pytest.raises(InputError):
        ap.acquire(labels, fraction, np.zeros((4, 4)), appearance, rng)
    with pytest.raises(InputError):
        AcquisitionGeometry("oblique", 1.0, 1.0, 1.0, 0.0)
    with pytest.raises(InputError):
        AcquisitionGeometry("axial", 1.0, 1.0, 1.0, 0.0, fov_cuts=((0, 0, 0.5),))
