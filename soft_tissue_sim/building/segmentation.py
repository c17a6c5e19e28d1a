"""Classical segmentation of one organ in an intensity CT volume: the patent's first step.

:func:`segment` takes a Hounsfield window and a seed point per organ and runs the textbook
pipeline (scipy.ndimage, scikit-image):

1. light denoising: a Gaussian of 0.75 voxel standard deviation (cuts 12 HU of white noise to
   about 3 HU while blurring edges by under a voxel);
2. the intensity window [low, high] HU;
3. the 6-connected component of the window that contains the seed voxel;
4. morphological opening with a ball of ``opening_radius`` (cuts thin bridges to neighbours and
   the partial-volume rims round brighter or darker structures), then the component that holds
   the seed again; then closing with a ball of ``closing_radius`` (closes notches and small
   vessels); radii in metres, turned into voxels per axis with the voxel spacing;
5. filling of enclosed holes (cysts, vessels inside the organ).

Limits, stated honestly:

- Organs of similar density that touch merge into one component (liver and spleen, kidney and
  enhancing bowel, gallbladder and duodenum); opening cuts only bridges thinner than its ball,
  and a larger ball also rounds off the organ's own thin parts.
- Partial volume: boundary voxels mix tissues, so the window's bounds move the surface by up to
  about a voxel; a window edge that lies between two tissues' HU also picks up the thin rim
  where they blur into each other (the opening removes a rim thinner than its ball).
- It needs a seed point and a window per organ, chosen by a person for the scan at hand, and the
  window depends on the contrast phase (the liver is about 60 HU without contrast, 100-110 HU in
  the portal-venous phase; the kidney cortex goes from 30 to over 150 HU), the scanner, the
  reconstruction kernel and the noise level.
- Pathology (tumours, cysts of other density), metal and beam-hardening artefacts, motion and
  strong noise break the window assumption; holes open to the outside are not filled.
- It is a baseline for synthetic or clean data: for patient data, use a labelled segmentation
  (3D Slicer, TotalSegmentator) and a ``label`` source instead.
"""
from __future__ import annotations

import numpy as np
from scipy import ndimage

from soft_tissue_sim import portable

from .volume import Volume, VolumeError

#: Standard deviation of the denoising Gaussian, voxels.
DENOISE_SIGMA_VOXELS = 0.75


def ball(radius: float, spacing: np.ndarray) -> np.ndarray:
    """Structuring element of the voxels whose centres lie within ``radius`` of the centre.

    radius : m; spacing : (3,) float, m per voxel along each axis
    returns : (2a+1, 2b+1, 2c+1) bool, an ellipsoid in voxels for anisotropic spacing
    """
    half = np.floor(radius / np.asarray(spacing)).astype(int)
    offsets = np.ogrid[tuple(slice(-n, n + 1) for n in half)]
    return sum((o * s) ** 2 for o, s in zip(offsets, spacing)) <= radius ** 2 + 1e-18


def _component(mask: np.ndarray, seed: tuple[int, int, int]) -> np.ndarray:
    """The 6-connected component of ``mask`` containing the ``seed`` voxel (all False if the
    seed is not in the mask)."""
    if not mask[seed]:
        return np.zeros_like(mask)
    labels, _ = ndimage.label(mask)
    return labels == labels[seed]


def segment(volume: Volume, window_hu: tuple[float, float], seed: np.ndarray,
            closing_radius: float = 0.0, opening_radius: float = 0.0,
            name: str = '') -> np.ndarray:
    """Segment the organ containing ``seed`` by intensity window and connectivity.

    volume : CT volume, HU; window_hu : (low, high) HU, inclusive
    seed : (3,) float, m, a world point inside the organ
    closing_radius, opening_radius : m, ball radii of the clean-up (0: skip that step)
    name : names the organ and source in messages
    returns : (I, J, K) bool mask on the volume's grid

    Raises :class:`VolumeError` naming ``name`` if the seed lies outside the volume, its
    (denoised) HU value is outside the window, or the opening erases the organ.
    """
    low, high = float(window_hu[0]), float(window_hu[1])
    seed = np.asarray(seed, dtype=np.float64).reshape(3)
    where = f'{name}: ' if name else ''
    if not volume.contains(seed[None])[0]:
        corners = volume.index_to_world(np.array([[0, 0, 0], np.subtract(volume.data.shape, 1)]))
        raise VolumeError(f'{where}seed {seed.tolist()} m lies outside the volume (voxel '
                          f'centres span {corners.min(axis=0).round(4).tolist()} to '
                          f'{corners.max(axis=0).round(4).tolist()} m)')
    voxel = tuple(int(v) for v in np.rint(volume.world_to_index(seed[None])[0]))
    smooth = portable.gaussian_filter(volume.data.astype(np.float32), DENOISE_SIGMA_VOXELS)
    found = float(smooth[voxel])
    if not low <= found <= high:
        raise VolumeError(f'{where}the seed {seed.tolist()} m (voxel {list(voxel)}) has '
                          f'{found:.0f} HU after denoising, outside the window [{low:g}, '
                          f'{high:g}] HU')
    mask = _component((smooth >= low) & (smooth <= high), voxel)
    del smooth
    spacing = volume.spacing
    # Work in the component's box, with room for the structuring elements.
    margin = np.ceil((opening_radius + closing_radius) / spacing).astype(int) + 1
    box = ndimage.find_objects(mask.astype(np.uint8))[0]
    box = tuple(slice(max(s.start - m, 0), min(s.stop + m, n))
                for s, m, n in zip(box, margin, mask.shape))
    part = mask[box]
    local_seed = tuple(v - s.start for v, s in zip(voxel, box))
    if opening_radius > 0:
        part = ndimage.binary_opening(part, ball(opening_radius, spacing))
        part = _component(part, local_seed)
        if not part.any():
            raise VolumeError(f'{where}an opening of radius {opening_radius * 1e3:g} mm erases '
                              f'the region round the seed {seed.tolist()} m: use a smaller '
                              'opening_radius or a seed deeper inside the organ')
    if closing_radius > 0:
        element = ball(closing_radius, spacing)
        pad = np.array(element.shape) // 2
        padded = np.pad(part, [(p, p) for p in pad])
        part = ndimage.binary_closing(padded, element)[tuple(slice(p, -p or None) for p in pad)]
    part = ndimage.binary_fill_holes(part)
    result = np.zeros_like(mask)
    result[box] = part
    return result
