"""Volumes in world metres (NIfTI, NRRD) and organ surfaces from their masks."""
from __future__ import annotations

import gzip
import math
import re

import nibabel as nib
import nrrd
import numpy as np
import pytest
import trimesh

from soft_tissue_sim.building.surface import decimated
from soft_tissue_sim.building.volume import (Volume, VolumeError, label_mask, load_volume,
                                             mask_surface)
from soft_tissue_sim.errors import InputError


def _rotation(axis, degrees: float) -> np.ndarray:
    """(3, 3) rotation about a unit axis (Rodrigues)."""
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    t = math.radians(degrees)
    return np.eye(3) + math.sin(t) * k + (1 - math.cos(t)) * k @ k


def _world_grid(shape, affine_m: np.ndarray) -> np.ndarray:
    """World coordinates (m) of every voxel centre: (I, J, K, 3)."""
    ijk = np.indices(shape).reshape(3, -1).T
    return (ijk @ affine_m[:3, :3].T + affine_m[:3, 3]).reshape(*shape, 3)


def _save_nifti(path, data, affine_mm, units='mm'):
    image = nib.Nifti1Image(data, affine_mm)
    image.header.set_xyzt_units(units)
    nib.save(image, str(path))
    return path


# A sphere (label 1) and a box (label 2) on anisotropic voxels (1.2 x 1.5 x 2 mm).
SPACING_MM = np.array([1.2, 1.5, 2.0])
SPHERE_C, SPHERE_R = np.array([0.05, 0.045, 0.05]), 0.03          # m
BOX = (slice(90, 140), slice(10, 40), slice(10, 35))              # 6 x 4.5 x 5 cm


@pytest.fixture(scope='module')
def labels_nifti(tmp_path_factory):
    shape = (150, 60, 50)
    affine_mm = np.diag([*SPACING_MM, 1.0])
    world = _world_grid(shape, np.diag([*SPACING_MM / 1000, 1.0]))
    data = np.zeros(shape, dtype=np.uint8)
    data[np.linalg.norm(world - SPHERE_C, axis=-1) <= SPHERE_R] = 1
    data[BOX] = 2
    return _save_nifti(tmp_path_factory.mktemp('nifti') / 'labels.nii.gz', data, affine_mm)


def test_nifti_in_metres_and_label_volumes_match_voxel_counts(labels_nifti):
    volume = load_volume(labels_nifti)
    assert volume.data.shape == (150, 60, 50)
    assert volume.voxel_volume == pytest.approx(np.prod(SPACING_MM) * 1e-9)
    np.testing.assert_allclose(volume.spacing, SPACING_MM / 1000)
    box_m3 = np.prod([(s.stop - s.start) * h for s, h in zip(BOX, SPACING_MM / 1000)])
    analytic = {1: 4 / 3 * math.pi * SPHERE_R ** 3, 2: box_m3}
    for label, exact in analytic.items():
        mask = label_mask(volume, label, 'labels.nii.gz')
        voxels_m3 = mask.sum() * volume.voxel_volume
        assert voxels_m3 == pytest.approx(exact, rel=0.03)
        smooth, notes = mask_surface(volume, mask, 0.006, f'label {label}')
        assert smooth.edges_unique_length.mean() < 0.002  # at the detail of the voxels
        assert any('Taubin-smoothed' in n for n in notes)
        # What the builder makes the tets from: decimated toward half the target edge.
        surface, notes = decimated(smooth, 0.003, 'tet surface')
        assert surface.is_watertight and surface.is_winding_consistent
        assert surface.volume == pytest.approx(voxels_m3, rel=0.03)
        assert notes[0].startswith('tet surface: decimated from')
        assert 0.002 <= surface.edges_unique_length.mean() <= 0.0045
    sphere, _ = mask_surface(volume, label_mask(volume, 1, 'x'), 0.006, 'sphere')
    np.testing.assert_allclose(sphere.centroid, SPHERE_C, atol=3e-4)
    radii = np.linalg.norm(sphere.vertices - SPHERE_C, axis=1)
    assert np.abs(radii - SPHERE_R).max() < 1.5e-3


def _assert_outward(mesh: trimesh.Trimesh, centre, semi_axes) -> None:
    """Closed, positive volume, and every face normal within 60 degrees of the outward normal of
    the world ellipsoid (centre, semi-axes: m) that the mask sampled."""
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    gradient = (mesh.triangles_center - centre) / np.asarray(semi_axes) ** 2
    gradient /= np.linalg.norm(gradient, axis=1)[:, None]
    assert np.einsum('ij,ij->i', gradient, mesh.face_normals).min() > 0.5


@pytest.mark.parametrize('mirror', [False, True])
def test_rotated_shifted_affine_lands_in_the_right_world_place(tmp_path, mirror):
    # An ellipsoid defined in world coordinates, sampled on a rotated, shifted (and optionally
    # mirrored: negative determinant) voxel grid of 1.5 mm.
    rotation = _rotation([1.0, 2.0, 0.5], 35.0)
    if mirror:
        rotation = rotation @ np.diag([1.0, -1.0, 1.0])
    affine_mm = np.eye(4)
    affine_mm[:3, :3] = rotation * 1.5
    affine_mm[:3, 3] = [-120.0, 40.0, 310.0]
    affine_m = affine_mm.copy()
    affine_m[:3, :] /= 1000.0
    centre = affine_m[:3, :3] @ np.array([40.0, 40.0, 40.0]) + affine_m[:3, 3]
    semi = np.array([0.04, 0.025, 0.015])
    world = _world_grid((80, 80, 80), affine_m)
    data = (np.sum(((world - centre) / semi) ** 2, axis=-1) <= 1.0).astype(np.int16) * 7
    path = _save_nifti(tmp_path / 'oblique.nii', data, affine_mm)

    volume = load_volume(path)
    np.testing.assert_allclose(volume.affine, affine_m, atol=1e-9)
    np.testing.assert_allclose(volume.index_to_world([[40, 40, 40]])[0], centre, atol=1e-9)
    np.testing.assert_allclose(volume.world_to_index(centre[None])[0], [40, 40, 40], atol=1e-9)
    surface, _ = mask_surface(volume, label_mask(volume, 7, path.name), 0.005, 'ellipsoid')
    _assert_outward(surface, centre, semi)
    np.testing.assert_allclose(surface.centroid, centre, atol=5e-4)
    # The world-axis-aligned ellipsoid keeps its world extents despite the oblique grid.
    extents = surface.bounds[1] - surface.bounds[0]
    np.testing.assert_allclose(extents, 2 * semi, atol=2.5e-3)
    assert surface.volume == pytest.approx(4 / 3 * math.pi * semi.prod(), rel=0.04)


def test_nrrd_in_lps_space_lands_in_ras(tmp_path):
    # A sphere at LPS (30, -20, 50) mm is at RAS (-30, 20, 50) mm.
    directions = np.diag([1.5, 1.5, 2.0])
    origin_lps = np.array([-10.0, -80.0, 0.0])
    shape = (60, 60, 50)
    ijk = np.indices(shape).reshape(3, -1).T
    lps = (ijk @ directions.T + origin_lps).reshape(*shape, 3)
    centre_lps = np.array([30.0, -20.0, 50.0])
    data = (np.linalg.norm(lps - centre_lps, axis=-1) <= 20.0).astype(np.uint8) * 3
    header = {'space': 'left-posterior-superior', 'space directions': directions,
              'space origin': origin_lps, 'space units': ['mm', 'mm', 'mm']}
    for name in ('sphere.nrrd', 'sphere.nhdr'):
        nrrd.write(str(tmp_path / name), data, header)
        volume = load_volume(tmp_path / name)
        expected = np.diag([-1.0, -1.0, 1.0]) @ centre_lps / 1000.0
        np.testing.assert_allclose(volume.index_to_world(
            np.argwhere(volume.data == 3)).mean(axis=0), expected, atol=1e-4)
        surface, _ = mask_surface(volume, label_mask(volume, 3, name), 0.005, 'sphere')
        # LPS -> RAS flips two axes (determinant +1 again): still wound outward.
        _assert_outward(surface, expected, [0.02] * 3)
        np.testing.assert_allclose(surface.centroid, expected, atol=5e-4)


def test_a_single_frame_4d_volume_is_squeezed_and_units_are_honoured(tmp_path):
    data = np.zeros((20, 20, 20, 1), dtype=np.int16)
    data[5:15, 5:15, 5:15, 0] = 1
    path = _save_nifti(tmp_path / 'frame.nii.gz', data, np.diag([2.0, 2.0, 2.0, 1.0]),
                       units='micron')
    volume = load_volume(path)
    assert volume.data.shape == (20, 20, 20)
    assert volume.voxel_volume == pytest.approx((2e-6) ** 3)


def test_absent_label_names_the_source_and_the_labels_present(labels_nifti):
    volume = load_volume(labels_nifti)
    with pytest.raises(VolumeError, match=r'liver \(labels.nii.gz\).*label 5 is absent.*'
                                          r'labels present: 1, 2$'):
        label_mask(volume, 5, 'liver (labels.nii.gz)')


def test_bad_files_are_refused_naming_the_file(tmp_path, labels_nifti):
    truncated = tmp_path / 'truncated.nii.gz'
    truncated.write_bytes(labels_nifti.read_bytes()[:3000])
    garbage = tmp_path / 'garbage.nii'
    garbage.write_bytes(b'this is not a NIfTI file' * 20)
    gzipped_noise = tmp_path / 'noise.nii.gz'
    gzipped_noise.write_bytes(gzip.compress(bytes(range(256)) * 10))
    bad_nrrd = tmp_path / 'bad.nrrd'
    bad_nrrd.write_text('NRRD0004\ntype: banana\n\n')
    flat = _save_nifti(tmp_path / 'flat.nii', np.ones((10, 12), np.int16), np.eye(4))
    four_d = _save_nifti(tmp_path / 'four_d.nii', np.ones((4, 4, 4, 3), np.int16), np.eye(4))
    singular = tmp_path / 'singular.nrrd'  # two parallel axes (nibabel cannot write one)
    nrrd.write(str(singular), np.ones((4, 4, 4), np.int16),
               {'space': 'RAS', 'space directions': [[1.0, 0, 0], [2.0, 0, 0], [0, 0, 1.0]]})
    other = tmp_path / 'labels.mha'
    other.write_bytes(b'x')
    cases = [(truncated, 'not a readable NIfTI'), (garbage, 'not a readable NIfTI'),
             (gzipped_noise, 'not a readable NIfTI'),
             (bad_nrrd, 'not a readable NRRD'), (flat, 'not 3-D'), (four_d, 'not 3-D'),
             (singular, 'singular'), (other, 'not a volume format'),
             (tmp_path / 'missing.nrrd', 'no such file')]
    for path, message in cases:
        with pytest.raises(VolumeError, match=message) as info:
            load_volume(path)
        assert str(path) in str(info.value)
        assert isinstance(info.value, InputError)


def test_mask_surface_keeps_the_largest_component_and_refuses_empty_or_tiny_masks():
    h = 0.0015
    volume = Volume(np.zeros((60, 40, 40), np.int16), np.diag([h, h, h, 1.0]))
    world = _world_grid(volume.data.shape, volume.affine)
    big = np.linalg.norm(world - [0.03, 0.03, 0.03], axis=-1) <= 0.02
    small = np.linalg.norm(world - [0.075, 0.03, 0.03], axis=-1) <= 0.006
    hollow = big & (np.linalg.norm(world - [0.03, 0.03, 0.03], axis=-1) > 0.008)
    surface, notes = mask_surface(volume, hollow | small, 0.006, 'organ')
    _assert_outward(surface, [0.03, 0.03, 0.03], [0.02] * 3)
    assert surface.volume == pytest.approx(big.sum() * h ** 3, rel=0.03)  # cavity filled
    assert any('dropped 1 disconnected component' in n for n in notes)
    assert any('filled internal cavities' in n for n in notes)
    with pytest.raises(VolumeError, match='organ: the mask is empty'):
        mask_surface(volume, np.zeros(volume.data.shape, bool), 0.006, 'organ')
    with pytest.raises(VolumeError, match='organ: the mask is too small for a target edge of '
                                          '8 mm'):
        mask_surface(volume, small, 0.008, 'organ')
    with pytest.raises(VolumeError, match='not on the volume grid'):
        mask_surface(volume, big[:-1], 0.006, 'organ')


def _ellipsoid_labels(n: int = 60) -> np.ndarray:
    """Label 3 on an ellipsoid of semi-axes 0.45, 0.33 and 0.28 of the (n, n, n) grid."""
    ijk = (np.indices((n, n, n)) - (n - 1) / 2) / n
    inside = (ijk[0] / 0.45) ** 2 + (ijk[1] / 0.33) ** 2 + (ijk[2] / 0.28) ** 2 <= 1
    return inside.astype(np.uint8) * 3


@pytest.mark.parametrize('kind, voxels', [
    ('NIfTI saying metres, holding mm', '1500 x 1500 x 1500 mm'),
    ('NRRD in metres, holding mm', '1500 x 1500 x 1500 mm'),
    ('NIfTI of 100 mm voxels', '100 x 100 x 100 mm'),
    ('NIfTI of 1e-6 mm voxels', '1e-06 x 1e-06 x 1e-06 mm'),
])
def test_a_mask_of_implausible_world_size_is_refused_before_meshing(tmp_path, kind, voxels):
    data = _ellipsoid_labels()
    if kind.startswith('NRRD'):
        path = tmp_path / 'labels.nrrd'
        nrrd.write(str(path), data, {'space': 'right-anterior-superior',
                                     'space directions': np.diag([1.5, 1.5, 1.5]),
                                     'space units': ['m', 'm', 'm']})
    else:
        size, units = {'NIfTI saying metres, holding mm': (1.5, 'meter'),
                       'NIfTI of 100 mm voxels': (100.0, 'mm'),
                       'NIfTI of 1e-6 mm voxels': (1e-6, 'mm')}[kind]
        path = _save_nifti(tmp_path / 'labels.nii.gz', data, np.diag([size] * 3 + [1.0]), units)
    volume = load_volume(path)
    with pytest.raises(InputError, match=rf'^liver: [\d.e+-]+ m across with voxels of '
                                         rf'{re.escape(voxels)}, not plausible for an organ'):
        mask_surface(volume, label_mask(volume, 3, 'liver'), 0.008, 'liver')
