"""CT/MRI and label volumes in world coordinates, and organ surfaces from their masks.

A :class:`Volume` is a 3-D voxel array plus the affine that maps voxel indices to world
coordinates, RAS (+x patient right, +y anterior, +z superior), in METRES. Volumes come from NIfTI
(.nii, .nii.gz, read with nibabel) and NRRD (.nrrd, .nhdr, read with pynrrd) files, or from the
built-in phantom (:mod:`.phantom`). A label (or segmentation) mask becomes a closed, outward-wound
triangle surface by :func:`mask_surface`: marching cubes and Taubin smoothing (the builder then
decimates it, :func:`.surface.decimated`).

Voxel-centre convention: index (i, j, k) is the centre of a voxel; the voxel covers half a
spacing either side of it.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from scipy import ndimage

from soft_tissue_sim.errors import InputError, file_problem

from .surface import check_size, closed

#: File name endings :func:`load_volume` reads.
VOLUME_SUFFIXES = ('.nii', '.nii.gz', '.nrrd', '.nhdr')

#: NIfTI xyzt_units spatial codes (as nibabel names them), in metres; 'unknown' means mm.
_NIFTI_UNITS = {'meter': 1.0, 'mm': 1e-3, 'micron': 1e-6, 'unknown': 1e-3}

#: NRRD ``space units`` strings, in metres.
_NRRD_UNITS = {'m': 1.0, 'meter': 1.0, 'meters': 1.0, 'cm': 1e-2, 'mm': 1e-3,
               'millimeter': 1e-3, 'millimeters': 1e-3, 'um': 1e-6, 'micron': 1e-6}

#: NRRD ``space`` values and the sign of each world axis that turns them into RAS.
_NRRD_SPACES = {'right-anterior-superior': (1, 1, 1), 'ras': (1, 1, 1),
                'left-anterior-superior': (-1, 1, 1), 'las': (-1, 1, 1),
                'left-posterior-superior': (-1, -1, 1), 'lps': (-1, -1, 1),
                'scanner-xyz': (1, 1, 1), '3d-right-handed': (1, 1, 1)}

#: Taubin smoothing passes (half shrink, half inflate): enough to remove the voxel staircase.
_TAUBIN_ITERATIONS = 20

class VolumeError(InputError):
    """A volume, label or mask that cannot be used; the message names the file or source."""


@dataclass
class Volume:
    """A 3-D voxel array in world coordinates.

    data : (I, J, K) array (HU for CT, integer labels for a segmentation)
    affine : (4, 4) float, maps homogeneous voxel indices (i, j, k, 1) to world RAS, m
    """

    data: np.ndarray
    affine: np.ndarray

    def __post_init__(self) -> None:
        self.affine = np.asarray(self.affine, dtype=np.float64)
        if self.data.ndim != 3 or self.affine.shape != (4, 4):
            raise ValueError(f'a Volume needs 3-D data and a (4, 4) affine, got data of shape '
                             f'{self.data.shape} and an affine of shape {self.affine.shape}')

    @property
    def voxel_volume(self) -> float:
        """Volume of one voxel, m^3."""
        return float(abs(np.linalg.det(self.affine[:3, :3])))

    @property
    def spacing(self) -> np.ndarray:
        """(3,) float, m: the length of one voxel step along each index axis."""
        return np.linalg.norm(self.affine[:3, :3], axis=0)

    def index_to_world(self, ijk: np.ndarray) -> np.ndarray:
        """Voxel indices (fractional allowed) to world points.

        ijk : (k, 3) float; returns : (k, 3) float, m, RAS
        """
        ijk = np.asarray(ijk, dtype=np.float64).reshape(-1, 3)
        return ijk @ self.affine[:3, :3].T + self.affine[:3, 3]

    def world_to_index(self, points: np.ndarray) -> np.ndarray:
        """World points to fractional voxel indices.

        points : (k, 3) float, m, RAS; returns : (k, 3) float
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.linalg.solve(self.affine[:3, :3], (points - self.affine[:3, 3]).T).T

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Whether world points fall in a voxel of the volume.

        points : (k, 3) float, m; returns : (k,) bool
        """
        ijk = np.rint(self.world_to_index(points))
        return np.all((ijk >= 0) & (ijk < np.array(self.data.shape)), axis=1)


def _suffix(path: Path) -> str:
    name = path.name.lower()
    return '.nii.gz' if name.endswith('.nii.gz') else path.suffix.lower()


def _read_nifti(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import nibabel as nib
    try:
        image = nib.load(str(path), mmap=False)
        data = np.asanyarray(image.dataobj)
        affine = np.array(image.affine, dtype=np.float64)
        unit = image.header.get_xyzt_units()[0]
    except Exception as exc:  # nibabel raises many types for broken or truncated files
        raise VolumeError(f'{path}: not a readable NIfTI file ({exc})') from exc
    if unit not in _NIFTI_UNITS:
        raise VolumeError(f'{path}: unsupported NIfTI spatial unit {unit!r}')
    affine[:3, :] *= _NIFTI_UNITS[unit]
    return data, affine


def _read_nrrd(path: Path) -> tuple[np.ndarray, np.ndarray]:
    import nrrd
    try:
        data, header = nrrd.read(str(path))
    except Exception as exc:  # pynrrd raises NRRDError, ValueError, OSError, zlib errors...
        raise VolumeError(f'{path}: not a readable NRRD file ({exc})') from exc
    ndim = data.ndim
    if 'space directions' in header:
        rows = [None if d is None or not np.all(np.isfinite(d)) else np.asarray(d, float)
                for d in header['space directions']]
        spatial = [i for i, d in enumerate(rows) if d is not None]
        if len(spatial) != 3 or any(len(rows[i]) != 3 for i in spatial):
            raise VolumeError(f'{path}: NRRD space directions must give 3 spatial axes in 3-D '
                              f'space, got {header["space directions"]!r}')
        # Drop one non-spatial axis of length one (a single frame or component).
        other = [i for i in range(ndim) if i not in spatial]
        if any(data.shape[i] != 1 for i in other):
            raise VolumeError(f'{path}: the volume is not 3-D (shape {data.shape})')
        data = data.reshape([data.shape[i] for i in spatial])
        linear = np.column_stack([rows[i] for i in spatial])
        origin = np.asarray(header.get('space origin', np.zeros(3)), dtype=np.float64)
    else:
        if ndim != 3:
            raise VolumeError(f'{path}: the volume is not 3-D (shape {data.shape})')
        spacings = np.asarray(header.get('spacings', np.ones(3)), dtype=np.float64)
        linear = np.diag(np.where(np.isfinite(spacings), spacings, 1.0))
        origin = np.zeros(3)
    space = str(header.get('space', 'right-anterior-superior')).lower().removesuffix('-time')
    if space not in _NRRD_SPACES:
        raise VolumeError(f'{path}: unsupported NRRD space {header.get("space")!r} '
                          f'(expected one of {sorted(_NRRD_SPACES)})')
    units = header.get('space units', ['mm'] * 3)
    units = [str(u).lower() for u in units if u is not None and str(u) != '']
    if len(set(units)) > 1 or (units and units[0] not in _NRRD_UNITS):
        raise VolumeError(f'{path}: unsupported NRRD space units {header.get("space units")!r}')
    scale = _NRRD_UNITS[units[0]] if units else 1e-3
    affine = np.eye(4)
    affine[:3, :3] = linear
    affine[:3, 3] = origin
    affine[:3, :] *= np.array(_NRRD_SPACES[space], dtype=np.float64)[:, None] * scale
    return data, affine


def load_volume(path: str | os.PathLike) -> Volume:
    """Read a NIfTI (.nii, .nii.gz) or NRRD (.nrrd, .nhdr) volume into world RAS metres.

    NIfTI: nibabel's affine (the sform when its code is set, else the qform), scaled by the
    header's spatial unit (mm when unstated). NRRD: ``space directions`` and ``space origin``
    (or ``spacings``), LPS and LAS spaces turned into RAS (no ``space`` field: taken as RAS),
    ``space units`` honoured (mm when unstated). A 4-D volume with a single frame (or one
    non-spatial NRRD axis of length one) is squeezed to 3-D.

    Raises :class:`VolumeError` naming the file for an unknown extension, an unreadable or
    corrupt file, data that is not 3-D, or a singular or non-finite affine.
    """
    path = Path(path)
    suffix = _suffix(path)
    if suffix not in VOLUME_SUFFIXES:
        raise VolumeError(f'{path}: not a volume format (expected one of '
                          f'{", ".join(VOLUME_SUFFIXES)})')
    problem = file_problem(path)
    if problem:
        raise VolumeError(f'{path}: {problem}')
    data, affine = _read_nifti(path) if suffix in ('.nii', '.nii.gz') else _read_nrrd(path)
    if not (np.issubdtype(data.dtype, np.integer) or np.issubdtype(data.dtype, np.floating)
            or data.dtype == bool):
        raise VolumeError(f'{path}: voxel type {data.dtype} is not a number (RGB or complex '
                          'volumes are not supported)')
    if data.ndim == 4 and data.shape[3] == 1:
        data = data[..., 0]
    if data.ndim != 3:
        raise VolumeError(f'{path}: the volume is not 3-D (shape {data.shape})')
    if min(data.shape) < 2:
        raise VolumeError(f'{path}: the volume is a single slice thick (shape {data.shape})')
    linear = affine[:3, :3]
    if not np.all(np.isfinite(affine)):
        raise VolumeError(f'{path}: the voxel-to-world affine is not finite')
    if abs(np.linalg.det(linear)) <= 1e-9 * np.linalg.norm(linear, axis=0).prod():
        raise VolumeError(f'{path}: the voxel-to-world affine is singular (zero voxel size or '
                          'parallel axes)')
    return Volume(np.ascontiguousarray(data), affine)


def label_mask(volume: Volume, label: int, source_name: str) -> np.ndarray:
    """Voxels of one label value.

    returns : (I, J, K) bool
    Raises :class:`VolumeError` naming ``source_name`` and the labels present if ``label`` is
    absent.
    """
    mask = volume.data == label
    if not mask.any():
        present = np.unique(volume.data)
        present = present[present != 0]
        shown = ', '.join(f'{v:g}' for v in present[:20])
        more = f' and {len(present) - 20} more' if len(present) > 20 else ''
        raise VolumeError(f'{source_name}: label {label} is absent from the volume; labels '
                          f'present: {shown or "none (all voxels are 0)"}{more}')
    return mask


def _largest_component(mask: np.ndarray) -> tuple[np.ndarray, int, int]:
    """The largest 6-connected component of a mask.

    returns : (I, J, K) bool, number of components dropped, number of voxels dropped
    """
    labels, count = ndimage.label(mask)
    if count <= 1:
        return mask, 0, 0
    sizes = np.bincount(labels.ravel())[1:]
    keep = int(np.argmax(sizes)) + 1
    return labels == keep, count - 1, int(sizes.sum() - sizes[keep - 1])


def mask_surface(volume: Volume, mask: np.ndarray, target_edge: float,
                 name: str) -> tuple[trimesh.Trimesh, list[str]]:
    """A closed, outward-wound, smooth triangle surface of a voxel mask, in world metres, at the
    detail of the voxels (the builder decimates it for the tets and the skin).

    Steps: keep the largest 6-connected component of the mask and fill its internal cavities;
    marching cubes (scikit-image) at level 0.5 on the zero-padded mask; vertices through the
    affine to world metres; Taubin smoothing (trimesh: removes the voxel staircase and keeps
    the volume, where plain Laplacian smoothing would shrink it).

    mask : (I, J, K) bool, on the grid of ``volume``; target_edge : m, the organ's resolution;
        name : for messages
    returns : the surface (watertight, positive volume, largest component only) and notes, a
        list of plain sentences saying what was done (components dropped, cavities filled,
        marching-cubes faces)

    Raises, naming ``name``, :class:`VolumeError` if the mask is empty, not on the volume's grid,
    or too small for ``target_edge`` (its equivalent-sphere diameter under 2 target edges), and
    :class:`~.surface.SurfaceError` if its size is not plausible for an organ
    (:func:`~.surface.check_size`: wrong spatial units or voxel size in the file's header); both
    before marching cubes.
    """
    from skimage.measure import marching_cubes

    mask = np.asarray(mask, dtype=bool)
    if mask.shape != volume.data.shape:
        raise VolumeError(f'{name}: mask of shape {mask.shape} is not on the volume grid '
                          f'{volume.data.shape}')
    if not mask.any():
        raise VolumeError(f'{name}: the mask is empty (no voxel selected)')
    notes: list[str] = []
    mask, dropped, dropped_voxels = _largest_component(mask)
    if dropped:
        notes.append(f'dropped {dropped} disconnected component(s) of {dropped_voxels} voxels '
                     f'({dropped_voxels * volume.voxel_volume * 1e6:.1f} mL) in all')
    # Crop to the component, one voxel of padding each side so marching cubes closes it.
    box = ndimage.find_objects(mask.astype(np.uint8))[0]
    offset = np.array([s.start for s in box], dtype=np.float64) - 1.0
    filled = ndimage.binary_fill_holes(mask[box])
    cavities = int(filled.sum() - mask[box].sum())
    if cavities:
        notes.append(f'filled internal cavities of {cavities} voxels')
    # The world extents of the surface marching cubes will give: the voxel centres on the mask's
    # shell, plus the axis-aligned extent of one voxel (half a voxel beyond them each side).
    shell = np.argwhere(filled & ~ndimage.binary_erosion(filled)) + offset + 1.0
    extents = np.ptp(volume.index_to_world(shell), axis=0) + np.abs(volume.affine[:3, :3]).sum(1)
    voxel_mm = ' x '.join(f'{s * 1e3:.4g}' for s in volume.spacing)
    check_size(extents, name, f'with voxels of {voxel_mm} mm',
               "check the spatial units and voxel size in the volume file's header")
    voxels = int(filled.sum())
    volume_m3 = voxels * volume.voxel_volume
    diameter = (6.0 * volume_m3 / np.pi) ** (1.0 / 3.0)
    if diameter < 2.0 * target_edge:
        raise VolumeError(f'{name}: the mask is too small for a target edge of '
                          f'{target_edge * 1e3:g} mm ({voxels} voxels, {volume_m3 * 1e6:.2f} mL, '
                          f'equivalent diameter {diameter * 1e3:.1f} mm; need at least 2 edges)')
    padded = np.pad(filled, 1).astype(np.float32)
    verts, faces, _, _ = marching_cubes(padded, level=0.5, allow_degenerate=False)
    mesh = trimesh.Trimesh(volume.index_to_world(verts + offset), faces, process=True)
    if mesh.volume < 0:
        mesh.invert()  # a negative-determinant affine mirrors the winding
    if not closed(mesh):
        raise VolumeError(f'{name}: marching cubes did not give a closed surface of the mask')
    trimesh.smoothing.filter_taubin(mesh, lamb=0.5, nu=0.52, iterations=_TAUBIN_ITERATIONS)
    notes.append(f'surface from {voxels} voxels ({volume_m3 * 1e6:.1f} mL): marching cubes '
                 f'{len(mesh.faces)} faces, Taubin-smoothed')
    return mesh, notes
