"""Classical segmentation (HU window, seed, connected component, opening, closing, holes)."""
from __future__ import annotations

import numpy as np
import pytest

from soft_tissue_sim.building.segmentation import ball, segment
from soft_tissue_sim.building.volume import Volume, VolumeError

H = 0.0015  # m, voxel size of the test volumes
RNG_SEED = 7


def _ct(shape=(80, 60, 60)) -> tuple[Volume, np.ndarray]:
    """A fat background (-100 HU) with 12 HU of noise; returns the volume and voxel centres (m)."""
    rng = np.random.default_rng(RNG_SEED)
    data = -100.0 + 12.0 * rng.standard_normal(shape)
    affine = np.diag([H, H, H, 1.0])
    affine[:3, 3] = [0.01, -0.02, 0.03]
    volume = Volume(data.astype(np.float32), affine)
    world = volume.index_to_world(np.indices(shape).reshape(3, -1).T).reshape(*shape, 3)
    return volume, world


def _ball(world, centre, radius):
    return np.linalg.norm(world - np.asarray(centre), axis=-1) <= radius


def _dice(a, b) -> float:
    return 2.0 * (a & b).sum() / (a.sum() + b.sum())


def test_the_component_of_the_seed_only_with_a_thin_bridge_cut_by_the_opening():
    volume, world = _ct()
    left_c, right_c = np.array([0.045, 0.025, 0.075]), np.array([0.095, 0.025, 0.075])
    left, right = _ball(world, left_c, 0.018), _ball(world, right_c, 0.018)
    # A rod 3 mm thick joins the two organs of the same HU.
    rod = ((np.abs(world[..., 1] - 0.025) <= 0.0015) & (np.abs(world[..., 2] - 0.075) <= 0.0015)
           & (world[..., 0] > left_c[0]) & (world[..., 0] < right_c[0]))
    volume.data[left | right | rod] += 200.0  # 100 HU organs in -100 HU fat
    merged = segment(volume, (0, 200), left_c, name='left')
    assert _dice(merged, left | right | rod) > 0.95  # joined organs of similar HU merge
    opened = segment(volume, (0, 200), left_c, opening_radius=0.003, name='left')
    assert _dice(opened, left) > 0.95
    assert not opened[right].any()
    # Without the bridge, the component alone separates them.
    volume.data[rod & ~left & ~right] -= 200.0
    alone = segment(volume, (0, 200), right_c, name='right')
    assert _dice(alone, right) > 0.95 and not alone[left].any()


def test_closing_fills_a_notch_and_enclosed_holes_are_filled():
    volume, world = _ct()
    centre = np.array([0.07, 0.025, 0.075])
    organ = _ball(world, centre, 0.025)
    cyst = _ball(world, centre + [-0.002, 0, -0.01], 0.007)     # a cyst of other HU inside
    notch = organ & (np.abs(world[..., 1] - 0.025) <= 0.0012) & (world[..., 0] > 0.08)
    volume.data[organ & ~cyst & ~notch] += 200.0
    plain = segment(volume, (0, 200), centre + [-0.012, 0, 0], name='organ')
    assert plain[cyst].all()                # the enclosed cyst is filled
    assert plain[notch].mean() < 0.3        # the notch, open to the outside, is not
    closed = segment(volume, (0, 200), centre + [-0.012, 0, 0], closing_radius=0.003,
                     name='organ')
    deep = notch & _ball(world, centre, 0.021)
    assert closed[deep].all()               # ... until closing bridges it (below the surface)
    assert _dice(closed, organ) > 0.97


def test_seed_errors_name_the_organ_and_what_was_found():
    volume, world = _ct()
    centre = np.array([0.07, 0.025, 0.075])
    volume.data[_ball(world, centre, 0.02)] += 200.0
    with pytest.raises(VolumeError, match=r'liver: seed \[0\.5, 0\.0, 0\.0\] m lies outside the '
                                          r'volume \(voxel centres span \[0\.01, -0\.02, 0\.03\]'):
        segment(volume, (0, 200), [0.5, 0.0, 0.0], name='liver')
    with pytest.raises(VolumeError, match=r'liver: the seed .* has -\d+ HU after denoising, '
                                          r'outside the window \[0, 200\] HU'):
        segment(volume, (0, 200), [0.02, 0.0, 0.04], name='liver')
    speck = np.array([0.03, 0.0, 0.04])
    volume.data[_ball(world, speck, 0.003)] += 200.0
    with pytest.raises(VolumeError, match='an opening of radius 4 mm erases'):
        segment(volume, (0, 200), speck, opening_radius=0.004, name='liver')


def test_ball_uses_the_voxel_spacing():
    element = ball(0.003, np.array([0.001, 0.0015, 0.003]))
    assert element.shape == (7, 5, 3)
    assert element[3, 2, 2] and element[3, 2, 0] and element[0, 2, 1]
    assert not element[0, 0, 1] and not element[1, 0, 0]
    assert ball(0.001, np.array([0.0015] * 3)).shape == (1, 1, 1)


def test_anisotropic_voxels_and_an_oblique_grid_segment_in_world_metres():
    # The same world sphere on an anisotropic, rotated grid: recovered in world coordinates.
    angle = np.radians(30.0)
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0],
                         [0, 0, 1]])
    affine = np.eye(4)
    affine[:3, :3] = rotation @ np.diag([0.001, 0.0015, 0.0025])
    affine[:3, 3] = [0.2, -0.1, 0.05]
    shape = (80, 60, 36)
    rng = np.random.default_rng(RNG_SEED)
    volume = Volume((-100.0 + 12.0 * rng.standard_normal(shape)).astype(np.float32), affine)
    world = volume.index_to_world(np.indices(shape).reshape(3, -1).T).reshape(*shape, 3)
    centre = volume.index_to_world([[40, 30, 18]])[0]
    organ = _ball(world, centre, 0.02)
    volume.data[organ] += 200.0
    mask = segment(volume, (0, 200), centre + [0.01, 0.0, 0.0], opening_radius=0.003,
                   closing_radius=0.003, name='sphere')
    assert _dice(mask, organ) > 0.93  # 2.5 mm slices: more partial volume
    np.testing.assert_allclose(world[mask].mean(axis=0), centre, atol=3e-4)
