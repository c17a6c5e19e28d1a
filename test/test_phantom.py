"""The synthetic abdominal CT phantom and the segmentation of the default scene from it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage

from soft_tissue_sim.building import scene as scene_mod
from soft_tissue_sim.building.phantom import abdominal_ct
from soft_tissue_sim.building.segmentation import segment
from soft_tissue_sim.building.surface import decimated
from soft_tissue_sim.building.volume import VolumeError, mask_surface

DEFAULT_SCENE = Path(__file__).resolve().parents[1] / 'config' / 'scenes' / 'default.yaml'

#: Which ground-truth labels each segmented structure of the default scene must recover.
TRUTH = {'liver': ('liver',), 'gallbladder': ('gallbladder',), 'kidney': ('kidney',),
         'skeleton': ('spine', 'ribs')}


@pytest.fixture(scope='module')
def phantom():
    return abdominal_ct()


@pytest.fixture(scope='module')
def default_scene():
    return scene_mod.load(DEFAULT_SCENE)


def _points(phantom, name: str) -> np.ndarray:
    """World voxel centres (m) of one label: (k, 3)."""
    return phantom.labels.index_to_world(
        np.argwhere(phantom.labels.data == phantom.label_names[name]))


def _principal_extents(points: np.ndarray, voxel: float) -> np.ndarray:
    """Extents (m) along the principal axes, longest first: (3,)."""
    centred = points - points.mean(axis=0)
    _, _, axes = np.linalg.svd(centred[::7], full_matrices=False)
    return np.ptp(centred @ axes.T, axis=0) + voxel


def test_deterministic_bit_for_bit(phantom):
    again = abdominal_ct()
    assert np.array_equal(again.ct.data, phantom.ct.data)
    assert np.array_equal(again.labels.data, phantom.labels.data)
    assert np.array_equal(again.ct.affine, phantom.ct.affine)
    other = abdominal_ct(seed=1)
    assert not np.array_equal(other.ct.data, phantom.ct.data)


def test_grid_types_and_frame(phantom):
    ct, labels = phantom.ct, phantom.labels
    assert ct.data.dtype == np.int16 and labels.data.dtype == np.uint8
    assert ct.data.shape == labels.data.shape and np.array_equal(ct.affine, labels.affine)
    np.testing.assert_allclose(ct.spacing, 0.0015)
    assert np.allclose(ct.affine[:3, :3], np.diag(np.diag(ct.affine[:3, :3])))  # RAS-aligned
    assert set(np.unique(labels.data)) == {0, *phantom.label_names.values()}
    assert ct.data.size * 3 < 30e6  # just big enough: about 7 M voxels


def test_anatomy_is_plausible(phantom):
    h = 0.0015
    liver, gb, kidney = (_points(phantom, n) for n in ('liver', 'gallbladder', 'kidney'))
    spine, ribs = _points(phantom, 'spine'), _points(phantom, 'ribs')
    voxel_l = h ** 3 * 1e3
    # Liver: on the patient's right (+x in RAS), 15-20 cm wide, 1.3-1.8 L, the highest organ.
    assert 0.15 <= np.ptp(liver[:, 0]) + h <= 0.20
    assert 1.3 <= len(liver) * voxel_l <= 1.8
    assert liver[:, 0].mean() > 0.03
    assert liver[:, 2].max() > max(gb[:, 2].max(), kidney[:, 2].max()) + 0.05
    # Gallbladder: 8-10 cm long, 3-4 cm wide, under and in front of the liver's centre.
    length, width, _ = _principal_extents(gb, h)
    assert 0.08 <= length <= 0.10 and 0.03 <= width <= 0.04
    assert 0.02 <= len(gb) * voxel_l <= 0.07
    assert gb[:, 2].mean() < liver[:, 2].mean() and gb[:, 1].mean() > liver[:, 1].mean()
    # Kidney: about 11 x 6 x 4 cm, posterior and inferior to the liver, on the right.
    np.testing.assert_allclose(_principal_extents(kidney, h), [0.11, 0.06, 0.04], rtol=0.15)
    assert kidney[:, 1].mean() < liver[:, 1].mean() - 0.03
    assert kidney[:, 2].mean() < liver[:, 2].mean() - 0.05
    assert kidney[:, 0].mean() > 0.05
    # Spine at the posterior midline; ribs on both sides, round the liver's height.
    assert abs(spine[:, 0].mean()) < 0.003 and spine[:, 1].mean() < -0.05
    assert ribs[:, 0].min() < -0.12 and ribs[:, 0].max() > 0.12
    assert ribs[:, 2].min() > liver[:, 2].min() and ribs[:, 2].max() > liver[:, 2].max() - 0.01


def test_organs_touch_where_they_should(phantom):
    labels, names = phantom.labels.data, phantom.label_names

    def adjacent(a: str, b: str) -> bool:
        return bool(ndimage.binary_dilation(labels == names[a])[labels == names[b]].any())

    assert adjacent('gallbladder', 'liver')  # in its fossa, touching (labels never overlap)
    assert adjacent('ribs', 'spine')         # one skeleton
    for a, b in (('liver', 'kidney'), ('liver', 'spine'), ('liver', 'ribs'),
                 ('gallbladder', 'kidney'), ('kidney', 'spine'), ('kidney', 'ribs')):
        assert not adjacent(a, b), (a, b)
    skeleton = np.isin(labels, [names['spine'], names['ribs']])
    assert ndimage.label(skeleton)[1] == 1


def test_hounsfield_values_and_noise(phantom):
    ct, labels, names = phantom.ct.data, phantom.labels.data, phantom.label_names

    def interior(name: str) -> np.ndarray:
        return ct[ndimage.binary_erosion(labels == names[name], iterations=3)]

    liver = interior('liver')
    assert 100 <= liver.mean() <= 110 and 10 <= liver.std() <= 15
    assert 0 <= np.median(interior('gallbladder')) <= 20
    assert 150 <= np.median(interior('kidney')) <= 180
    assert 400 <= np.median(ct[labels == names['spine']]) <= 1000
    assert 700 <= np.median(ct[labels == names['ribs']]) <= 1000
    assert abs(np.median(ct[:5, :5, :]) + 1000) < 5  # air outside the body
    # Subcutaneous fat of the anterior wall, at mid-height.
    i, j, k = (np.rint(phantom.ct.world_to_index([[0.0, 0.108, 0.0]])[0])).astype(int)
    assert -115 <= np.median(ct[i - 3:i + 4, j - 1:j + 2, k - 3:k + 4]) <= -85


def _segment_spec(scene, name: str):
    spec = next(s for s in (*scene.organs, *scene.hard_tissue) if s.name == name)
    return spec, spec.source.segment


def test_default_scene_uses_this_phantom(default_scene):
    assert {n: (v.phantom, v.phantom_seed, v.voxel_size)
            for n, v in default_scene.volumes.items()} == {'abdomen': ('abdominal_ct', 0, 0.0015)}
    segmented = {s.name for s in (*default_scene.organs, *default_scene.hard_tissue)
                 if s.source.segment is not None}
    assert segmented == set(TRUTH)


@pytest.mark.parametrize('name', sorted(TRUTH))
def test_default_scene_segments_each_organ_alone(phantom, default_scene, name):
    spec, s = _segment_spec(default_scene, name)
    mask = segment(phantom.ct, s.window_hu, s.seed, s.closing_radius, s.opening_radius, name)
    labels, names = phantom.labels.data, phantom.label_names
    truth = np.isin(labels, [names[t] for t in TRUTH[name]])
    dice = 2 * (mask & truth).sum() / (mask.sum() + truth.sum())
    assert dice >= 0.9, dice
    # No voxel of another organ, beyond the one-voxel partial-volume rim where they touch.
    others = mask & (labels > 0) & ~truth
    rim = ndimage.binary_dilation(truth, np.ones((3, 3, 3), bool))
    assert not (others & ~rim).any()
    assert others.sum() <= 0.01 * mask.sum()
    # The surface the builder makes the tets from: closed, outward, the mask's volume, in the
    # organ's place.
    smooth, _ = mask_surface(phantom.ct, mask, spec.resolution, name)
    surface, notes = decimated(smooth, spec.resolution / 2, 'tet surface')
    assert surface.is_watertight and surface.is_winding_consistent
    assert surface.volume == pytest.approx(mask.sum() * phantom.ct.voxel_volume, rel=0.02)
    truth_centre = phantom.ct.index_to_world(np.argwhere(truth)).mean(axis=0)
    np.testing.assert_allclose(surface.center_mass, truth_centre, atol=0.002)
    assert any('decimated' in n for n in notes)


def test_without_its_opening_the_gallbladder_window_leaks_round_the_liver(phantom,
                                                                            default_scene):
    _, s = _segment_spec(default_scene, 'gallbladder')
    assert s.opening_radius > 0
    leaked = segment(phantom.ct, s.window_hu, s.seed, s.closing_radius, 0.0, 'gallbladder')
    gallbladder = phantom.labels.data == phantom.label_names['gallbladder']
    assert leaked.sum() > 10 * gallbladder.sum()


def test_voxel_size_is_a_parameter_within_bounds(phantom):
    coarse = abdominal_ct(voxel_size=0.003)
    np.testing.assert_allclose(coarse.ct.spacing, 0.003)
    liver = phantom.label_names['liver']
    coarse_l = (coarse.labels.data == liver).sum() * coarse.ct.voxel_volume
    fine_l = (phantom.labels.data == liver).sum() * phantom.ct.voxel_volume
    assert coarse_l == pytest.approx(fine_l, rel=0.05)
    with pytest.raises(VolumeError, match=r'voxel_size 0.0002 m is outside \[0.0008, 0.005\]'):
        abdominal_ct(voxel_size=0.0002)
