"""A deterministic synthetic abdominal CT with ground-truth labels: the built-in default data.

:func:`abdominal_ct` gives the upper abdomen of a supine adult in world RAS metres (+x patient
right, +y anterior, +z superior, a right-handed frame as in NIfTI and 3D Slicer; origin on the body
axis at about the level of L1). The drawing code below places the patient's right at -x; the
finished volumes are mirrored along x (the grid is symmetric about x = 0) into RAS:

- body: an elliptic cross-section 33 x 24 cm with skin (+40 HU), subcutaneous fat (-100 HU), an
  abdominal muscle wall (+50 HU), paraspinal and psoas muscles, visceral fat inside (-90 HU), the
  lung bases above the diaphragm (-850 HU) and air outside (-1000 HU);
- liver (label 1, +105 HU, portal-venous phase): on the patient's right under the diaphragm dome,
  a smooth blend of a right-lobe and a left-lobe ellipsoid with a gentle seeded deformation,
  about 18 cm wide and 1.5 L, with a fossa for the gallbladder and a fat gap over the kidney;
- gallbladder (label 2, +12 HU bile): a pear about 9 x 3.5 cm in the liver's fossa on its
  inferior-anterior surface, touching the liver without overlap;
- right kidney (label 3, +165 HU): about 11 x 6 x 4 cm with a hilum, posterior and inferior to
  the liver, in perirenal fat;
- spine (label 4): vertebral bodies (+450 HU cancellous with a +900 HU cortex), discs (+90 HU),
  a continuous posterior arch (the fused pedicles, laminae and facets, +800 HU) round the spinal
  canal (+15 HU), spinous and transverse processes;
- ribs (label 5, +800 HU): four arcs a side (ribs 9-12) in the body wall round the liver, each
  joined to a transverse process, so spine and ribs are one connected skeleton;
- an aorta (+160 HU) left-anterior of the spine (not labelled).

Image formation: HU by tissue at voxel centres, a Gaussian partial-volume blur (0.6 voxel),
Gaussian noise (12 HU), rounded to int16. Labels are the tissue at each voxel centre, uint8.
Everything comes from one seeded numpy Generator: the same arguments give the same arrays, bit
for bit, with the same numpy build on the same kind of CPU (float32 sines and Gaussians may
differ in the last bit elsewhere). At 1.5 mm the volume is 233 x 173 x 173 voxels (35 x 26 x
26 cm) and takes well under a second to make.

Simplifications: no bowel, stomach, spleen, pancreas or vessels in the liver; the posterior arch
is one continuous bar (real facet joints would split it); the body is a cylinder; the organs
keep clear of each other by design (at least 8 mm of fat between liver, kidney, spine and
ribs), except the gallbladder in its fossa, so each window-and-seed segmentation has one answer.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from soft_tissue_sim import portable

from .volume import Volume, VolumeError

#: Ground-truth label values of :func:`abdominal_ct`.
LABELS = {'liver': 1, 'gallbladder': 2, 'kidney': 3, 'spine': 4, 'ribs': 5}

#: Hounsfield units of each tissue (before blur and noise).
HU = {'air': -1000, 'lung': -850, 'fat': -100, 'visceral_fat': -90, 'skin': 40, 'muscle': 50,
      'liver': 105, 'bile': 12, 'kidney': 165, 'aorta': 160, 'disc': 90, 'csf': 15,
      'cancellous': 450, 'cortical': 900, 'posterior_elements': 800, 'rib': 800}

#: Voxel sizes :func:`abdominal_ct` accepts, m (finer needs over 0.5 GB, coarser loses organs).
VOXEL_SIZE_RANGE = (0.0008, 0.005)

#: Field of view, m: x, y, z bounds of the volume (voxel centres lie inside).
FIELD_OF_VIEW = ((-0.175, 0.175), (-0.13, 0.13), (-0.10, 0.16))

_BODY_SEMI_AXES = (0.165, 0.12)   # m, x and y of the skin outline
_SKIN, _FAT, _WALL = 0.0025, 0.02, 0.038  # m, depth from the skin of each layer's inner side
_NOISE_HU = 12.0
_BLUR_VOXELS = 0.6


@dataclass
class Phantom:
    """A synthetic CT and its ground truth on the same grid.

    ct : Volume of int16 Hounsfield units; labels : Volume of uint8 label values
    label_names : organ name -> label value (see :data:`LABELS`)
    """

    ct: Volume
    labels: Volume
    label_names: dict[str, int]


def _rotation(axis: str, degrees: float) -> np.ndarray:
    """(3, 3) rotation about a world axis."""
    c, s = math.cos(math.radians(degrees)), math.sin(math.radians(degrees))
    i, j = {'x': (1, 2), 'y': (2, 0), 'z': (0, 1)}[axis]
    r = np.eye(3)
    r[i, i], r[i, j], r[j, i], r[j, j] = c, -s, s, c
    return r


class _Box:
    """A box of voxels of the grid: its index slices and voxel-centre axes (float32, m)."""

    def __init__(self, axes: list[np.ndarray], lo: np.ndarray, hi: np.ndarray) -> None:
        self.index = tuple(slice(int(a), int(b)) for a, b in zip(lo, hi))
        x, y, z = (a[s] for a, s in zip(axes, self.index))
        self.x, self.y, self.z = x[:, None, None], y[None, :, None], z[None, None, :]
        self.shape = (len(x), len(y), len(z))

    def ellipsoid(self, center, semi_axes, rotation: np.ndarray | None = None) -> np.ndarray:
        """Normalised ellipsoid field: < 0 inside, 0 on the surface (about distance / semi-axis).

        rotation : (3, 3), its columns are the ellipsoid's axes in world coordinates
        returns : (box shape) float32
        """
        d = (self.x - np.float32(center[0]), self.y - np.float32(center[1]),
             self.z - np.float32(center[2]))
        r = np.eye(3) if rotation is None else rotation
        total = np.zeros(self.shape, dtype=np.float32)
        for k in range(3):
            local = sum(np.float32(r[m, k]) * d[m] for m in range(3) if r[m, k] != 0.0)
            total += (local * np.float32(1.0 / semi_axes[k])) ** 2
        return np.sqrt(total) - np.float32(1.0)

    def ellipse(self, center, semi_axes) -> np.ndarray:
        """Normalised field of an elliptic cylinder along z: (i, j, 1) float32, < 0 inside."""
        return np.sqrt(((self.x - np.float32(center[0])) / np.float32(semi_axes[0])) ** 2
                       + ((self.y - np.float32(center[1])) / np.float32(semi_axes[1])) ** 2
                       ) - np.float32(1.0)


class _Grid:
    """The phantom's voxel grid (voxel centres, m) and boxes of it."""

    def __init__(self, voxel_size: float) -> None:
        self.h = voxel_size
        self.shape = tuple(int(round((hi - lo) / voxel_size)) for lo, hi in FIELD_OF_VIEW)
        self.origin = np.array([lo + 0.5 * voxel_size for lo, _ in FIELD_OF_VIEW])
        self.axes = [(o + voxel_size * np.arange(n)).astype(np.float32)
                     for o, n in zip(self.origin, self.shape)]
        self.all = _Box(self.axes, np.zeros(3, int), np.array(self.shape))

    def affine(self) -> np.ndarray:
        affine = np.diag([self.h, self.h, self.h, 1.0])
        affine[:3, 3] = self.origin
        return affine

    def box(self, lo, hi) -> _Box:
        """The voxels whose centres lie in the world box [lo, hi] (m), clipped to the grid."""
        first = np.ceil((np.asarray(lo) - self.origin) / self.h).astype(int).clip(0, self.shape)
        last = np.floor((np.asarray(hi) - self.origin) / self.h).astype(int) + 1
        return _Box(self.axes, first, last.clip(first, self.shape))


def _smooth_union(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum of two fields (blend width k, field units)."""
    h = np.clip(np.float32(0.5) + np.float32(0.5 / k) * (b - a), 0.0, 1.0)
    return b + (a - b) * h - np.float32(k) * h * (np.float32(1.0) - h)


def _waves(box: _Box, rng: np.random.Generator, wavelength: float, count: int,
           amplitude: float) -> np.ndarray:
    """A smooth random deformation field: a sum of plane waves, (box shape) float32."""
    total = np.zeros(box.shape, dtype=np.float32)
    for _ in range(count):
        direction = rng.normal(size=3)
        direction *= 2.0 * math.pi / wavelength / np.linalg.norm(direction)
        phase = rng.uniform(0.0, 2.0 * math.pi)
        total += np.float32(amplitude / math.sqrt(count)) * np.sin(
            np.float32(direction[0]) * box.x + np.float32(direction[1]) * box.y
            + np.float32(direction[2]) * box.z + np.float32(phase))
    return total


def abdominal_ct(voxel_size: float = 0.0015, seed: int = 0) -> Phantom:
    """A synthetic abdominal CT of a supine adult with ground-truth organ labels.

    voxel_size : m, isotropic, in :data:`VOXEL_SIZE_RANGE`
    seed : seeds the shape deformation and the image noise
    returns : :class:`Phantom` (ct in int16 HU, labels in uint8; see the module docstring)
    """
    low, high = VOXEL_SIZE_RANGE
    if not low <= voxel_size <= high:
        raise VolumeError(f'phantom abdominal_ct: voxel_size {voxel_size!r} m is outside '
                          f'[{low}, {high}] m')
    rng = np.random.default_rng(seed)
    g = _Grid(voxel_size)
    a = g.all

    # The cross-section (the same on every slice): body wall by depth under the skin, muscles,
    # aorta and the spine's cylinders.
    ax, ay = _BODY_SEMI_AXES
    inside = a.ellipse((0.0, 0.0), (ax, ay))[:, :, 0] <= 0
    depth = (ndimage.distance_transform_edt(inside) * g.h).astype(np.float32)
    section = np.full(inside.shape, HU['air'], dtype=np.float32)
    section[inside] = HU['skin']
    section[depth >= _SKIN] = HU['fat']
    section[depth >= _FAT] = HU['muscle']
    section[depth >= _WALL] = HU['visceral_fat']
    for side in (-1.0, 1.0):
        erector = (a.ellipse((side * 0.036, -0.09), (0.03, 0.024))[:, :, 0] < 0) & (depth > _FAT)
        section[erector] = HU['muscle']
        section[a.ellipse((side * 0.034, -0.05), (0.016, 0.016))[:, :, 0] < 0] = HU['muscle']
    aorta = a.ellipse((0.022, -0.024), (0.011, 0.011))[:, :, 0] < 0
    section[aorta] = HU['aorta']
    vertebra = a.ellipse((0.0, -0.055), (0.022, 0.016))[:, :, 0] < 0
    cancellous = a.ellipse((0.0, -0.055), (0.0205, 0.0145))[:, :, 0] < 0
    canal = a.ellipse((0.0, -0.082), (0.0085, 0.0075))[:, :, 0] < 0
    arch = (a.ellipse((0.0, -0.082), (0.016, 0.013))[:, :, 0] < 0) & ~canal & ~vertebra
    processes = (((a.ellipse((0.0, -0.1), (0.004, 0.014))[:, :, 0] < 0)
                  | (a.ellipse((0.0, -0.078), (0.052, 0.0055))[:, :, 0] < 0))
                 & ~canal & ~vertebra & ~arch)
    section[vertebra] = HU['cortical']
    section[cancellous] = HU['cancellous']
    section[arch] = HU['posterior_elements']
    section[canal] = HU['csf']
    cavity = (section == HU['visceral_fat']) & ~processes  # the abdominal cavity's fat
    # Distance from the spine and the aorta, m: the liver keeps 8 mm of fat from them.
    clearance = ndimage.distance_transform_edt(~(vertebra | arch | processes | aorta)) * g.h
    tissue = np.empty(g.shape, dtype=np.float32)
    tissue[...] = section[:, :, None]
    labels = np.zeros(g.shape, dtype=np.uint8)
    labels[...] = np.where(vertebra | arch, np.uint8(LABELS['spine']), np.uint8(0))[:, :, None]

    # Spine levels along z: 35 mm per level, an 8 mm disc between vertebral bodies, spinous and
    # transverse processes 14 mm high at mid-level.
    level = 0.035
    offset = a.z[0, 0] - np.float32(level) * np.round(a.z[0, 0] / np.float32(level))
    for k in np.flatnonzero(np.abs(offset) > (level - 0.008) / 2):
        tissue[:, :, k][vertebra] = HU['disc']
        labels[:, :, k][vertebra] = 0
    for k in np.flatnonzero(np.abs(offset) < 0.007):
        tissue[:, :, k][processes] = HU['posterior_elements']
        labels[:, :, k][processes] = LABELS['spine']

    # Lung bases above the diaphragm domes, with 5 mm of diaphragm muscle under them.
    dome = np.maximum(0.142 - 3.0 * ((a.x + 0.07) ** 2 + (a.y + 0.01) ** 2),
                      0.132 - 3.0 * ((a.x - 0.07) ** 2 + (a.y + 0.01) ** 2))[:, :, 0]
    above = a.z - dome[:, :, None]
    tissue[cavity[:, :, None] & (above > 0)] = HU['muscle']
    tissue[cavity[:, :, None] & (above > 0.005)] = HU['lung']
    del above

    # Kidney: a rotated ellipsoid (upper pole medial and posterior) minus a medial hilum of fat.
    kidney_rot = _rotation('y', 12.0) @ _rotation('z', -25.0) @ _rotation('x', 10.0)
    kidney_center, kidney_axes = (-0.088, -0.048, -0.035), (0.03, 0.021, 0.056)
    b = g.box((-0.135, -0.09, -0.1), (-0.04, 0.0, 0.03))
    kidney = b.ellipsoid(kidney_center, kidney_axes, kidney_rot) < 0
    hilum = b.ellipsoid((-0.058, -0.042, -0.04), (0.014, 0.009, 0.02), kidney_rot) < 0
    tissue[b.index][kidney & hilum] = HU['visceral_fat']
    tissue[b.index][kidney & ~hilum] = HU['kidney']
    labels[b.index][kidney & ~hilum] = LABELS['kidney']

    # Liver and gallbladder, in one box. The gallbladder is a pear along its long axis (fundus
    # anterior-inferior, neck posterior-superior); the liver blends a right and a left lobe,
    # deformed, lies under the diaphragm and inside the wall, and spares the gallbladder (its
    # fossa) and 9 mm round the kidney (the fat of the hepatorenal recess).
    b = g.box((-0.15, -0.1, -0.06), (0.1, 0.1, 0.16))
    gb_rot = _rotation('z', 20.0) @ _rotation('x', -35.0)
    d = (b.x + np.float32(0.045), b.y - np.float32(0.018), b.z + np.float32(0.002))
    u, v, w = (sum(np.float32(gb_rot[m, k]) * d[m] for m in range(3)) for k in range(3))
    radius = np.float32(0.0175) * (np.float32(0.8)
                                   + np.float32(0.25) * np.clip(v / np.float32(0.045), -1, 1))
    gallbladder = ((u / radius) ** 2 + (v / np.float32(0.045)) ** 2 + (w / radius) ** 2) < 1.0
    del d, u, v, w, radius
    right = b.ellipsoid((-0.072, -0.005, 0.065), (0.06, 0.072, 0.078), _rotation('y', -10.0))
    left = b.ellipsoid((0.0, 0.03, 0.087), (0.062, 0.04, 0.03), _rotation('y', 12.0))
    liver = (_smooth_union(right, left, 0.35) + _waves(b, rng, 0.12, 4, 0.05)) < 0
    del right, left
    i, j = b.index[:2]
    liver &= depth[i, j, None] >= _WALL + 0.002
    liver &= (dome[i, j, None] - b.z) > 0.004
    liver &= clearance[i, j, None] > 0.008
    liver &= ~gallbladder
    liver &= b.ellipsoid(kidney_center, np.add(kidney_axes, 0.009), kidney_rot) >= 0
    necks = _rib_necks(g, depth)
    for a0, b0 in necks:
        liver &= _segment_distance(b, a0, b0) > _RIB_NECK_RADIUS + 0.008
    gallbladder &= cavity[i, j, None]
    tissue[b.index][liver] = HU['liver']
    labels[b.index][liver] = LABELS['liver']
    tissue[b.index][gallbladder] = HU['bile']
    labels[b.index][gallbladder] = LABELS['gallbladder']
    del liver, gallbladder

    ribs = _ribs(g, depth, inside, necks)
    tissue[ribs] = HU['rib']
    labels[ribs] = LABELS['ribs']
    del ribs

    portable.gaussian_filter(tissue, _BLUR_VOXELS, output=tissue)
    tissue += rng.standard_normal(g.shape, dtype=np.float32) * np.float32(_NOISE_HU)
    ct = np.rint(tissue).clip(-1024, 3071).astype(np.int16)
    # Drawn with the patient's right at -x: mirror along x into RAS (voxel i <-> n-1-i is x <-> -x).
    ct, labels = np.ascontiguousarray(ct[::-1]), np.ascontiguousarray(labels[::-1])
    affine = g.affine()
    return Phantom(ct=Volume(ct, affine), labels=Volume(labels, affine.copy()),
                   label_names=dict(LABELS))


#: Ribs 9-12: (height of the posterior end, m; angular length round the body, degrees).
_RIBS = ((0.14, 110.0), (0.105, 95.0), (0.07, 75.0), (0.035, 50.0))
_RIB_DEPTH, _RIB_HALF_DEPTH, _RIB_HALF_HEIGHT, _RIB_NECK_RADIUS = 0.027, 0.0042, 0.0065, 0.0055
_RIB_START = math.radians(40.0)


def _rib_angle(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Angle round the body from the posterior midline (0) to the anterior midline (pi)."""
    ax, ay = _BODY_SEMI_AXES
    return portable.arctan2(np.abs(x) / ax, -y / ay)


def _rib_necks(g: _Grid, depth: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Segments (a, b), m, joining each transverse process tip to its rib's posterior end."""
    x, y = g.axes[0][:, None], g.axes[1][None, :]
    at_start = (np.abs(_rib_angle(x, y) - _RIB_START) < 0.02) & (np.abs(depth - _RIB_DEPTH) < g.h)
    necks = []
    for z0, _ in _RIBS:
        for side in (-1.0, 1.0):
            i, j = np.nonzero(at_start & (np.sign(x) == side))
            end = np.array([g.axes[0][i].mean(), g.axes[1][j].mean(), z0])
            necks.append((np.array([side * 0.048, -0.078, z0]), end))
    return necks


def _ribs(g: _Grid, depth: np.ndarray, inside: np.ndarray,
          necks: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """(I, J, K) bool mask of ribs 9-12 on each side (see :func:`abdominal_ct`).

    Each rib is an elliptic tube in the body wall, 27 mm under the skin, from 40 degrees round
    the body from the posterior midline to its anterior end, descending 35 mm over 180 degrees;
    a straight neck joins its posterior end to the tip of a transverse process.
    depth : (I, J) float32, m under the skin; inside : (I, J) bool, inside the skin
    """
    z = g.axes[2]
    band = inside & (np.abs(depth - np.float32(_RIB_DEPTH)) <= _RIB_HALF_DEPTH)
    bi, bj = np.nonzero(band)
    phi = _rib_angle(g.axes[0][bi], g.axes[1][bj])
    radial = ((depth[bi, bj] - np.float32(_RIB_DEPTH)) / np.float32(_RIB_HALF_DEPTH)) ** 2
    mask = np.zeros(g.shape, dtype=bool)
    for z0, length in _RIBS:
        on = (phi >= _RIB_START) & (phi <= _RIB_START + math.radians(length))
        centre_z = np.float32(z0) - np.float32(0.035 / math.pi) * (phi[on] - np.float32(_RIB_START))
        hit = (radial[on, None] + ((z[None, :] - centre_z[:, None])
                                   / np.float32(_RIB_HALF_HEIGHT)) ** 2) <= 1.0
        p, k = np.nonzero(hit)
        mask[bi[on][p], bj[on][p], k] = True
    for a, b in necks:
        box = g.box(np.minimum(a, b) - _RIB_NECK_RADIUS, np.maximum(a, b) + _RIB_NECK_RADIUS)
        mask[box.index] |= _segment_distance(box, a, b) <= _RIB_NECK_RADIUS
    return mask


def _segment_distance(box: _Box, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance (m) of each voxel centre of the box to the segment a-b (m): float32."""
    ab = (b - a).astype(np.float32)
    d = (box.x - np.float32(a[0]), box.y - np.float32(a[1]), box.z - np.float32(a[2]))
    t = np.clip((d[0] * ab[0] + d[1] * ab[1] + d[2] * ab[2]) / np.float32(ab @ ab), 0.0, 1.0)
    return np.sqrt((d[0] - t * ab[0]) ** 2 + (d[1] - t * ab[1]) ** 2 + (d[2] - t * ab[2]) ** 2)
