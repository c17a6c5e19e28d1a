"""The mass-spring tissue model as plain arrays, saved as a versioned .npz.

A model is what the builder produces and what the physics consumes. All organs share one particle
array; each organ owns a contiguous range of particles, tets, springs and surface triangles
(``*_offsets`` arrays of length ``n_organs + 1``), and a skin: a smooth closed surface finer than
the tets' boundary, each vertex bound to the four particles of a tet by barycentric weights
(:mod:`.skin`). Interfaces (repulsive springs between organs) and hard tissue (rigid surfaces,
for anchors and rendering) are stored beside them.

Units are SI throughout: metres, kilograms, seconds, newtons; positions are in the scene frame
named by ``frame_id``.
"""
from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import os
import tempfile
import typing
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from soft_tissue_sim.errors import InputError

#: Version of the .npz layout; a file of another version is refused on load.
FORMAT_VERSION = 2


class ModelFormatError(InputError):
    """A model file that is not a haptic_anatomy model of this format version."""


@dataclass(frozen=True)
class Material:
    """Tissue material of the mass-spring model (docs/physics.md).

    youngs_modulus : Pa
    density : kg/m^3
    damping_ratio : dimensionless, zeta in c_ij = zeta * 2 sqrt(k_ij mu_ij)
    bending_ratio : dimensionless, beta in k^b_ij = beta * k_ij * l0
    """

    youngs_modulus: float
    density: float
    damping_ratio: float
    bending_ratio: float


@dataclass(frozen=True)
class OrganInfo:
    """Per-organ metadata; the arrays live in :class:`TissueModel`."""

    name: str
    material: Material
    color: tuple[float, float, float]
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class InterfaceInfo:
    """A pair of organs joined by repulsive springs (interface springs).

    organs : names of the two organs; springs run from a particle of the first to one of the second
    capture_distance : m
    stiffness : N/m per spring
    damping_ratio : dimensionless zeta of the springs' damping (as :class:`Material`)
    bending_ratio : dimensionless beta of their bending term (as :class:`Material`)
    attached : True if the springs also pull (fused membrane), False for contact only
    """

    organs: tuple[str, str]
    capture_distance: float
    stiffness: float
    damping_ratio: float
    bending_ratio: float
    attached: bool


#: dtype of every array field of :class:`TissueModel`, in the order they are hashed and saved.
ARRAY_FIELDS: dict[str, type] = {
    'rest_positions': np.float64, 'masses': np.float64, 'fixed': np.bool_,
    'particle_organ': np.int32, 'tets': np.int64, 'springs': np.int64,
    'spring_stiffness': np.float64, 'spring_damping': np.float64, 'spring_bending': np.float64,
    'surface_triangles': np.int64, 'particle_offsets': np.int64, 'tet_offsets': np.int64,
    'spring_offsets': np.int64, 'triangle_offsets': np.int64, 'interface_pairs': np.int64,
    'interface_stiffness': np.float64, 'interface_damping': np.float64,
    'interface_bending': np.float64, 'interface_attached': np.bool_,
    'interface_offsets': np.int64, 'hard_vertices': np.float64, 'hard_triangles': np.int64,
    'hard_vertex_offsets': np.int64, 'hard_triangle_offsets': np.int64,
    'skin_vertices': np.float64, 'skin_triangles': np.int64, 'skin_particles': np.int64,
    'skin_weights': np.float64, 'skin_vertex_offsets': np.int64,
    'skin_triangle_offsets': np.int64,
}


@dataclass(eq=False)
class TissueModel:
    """A built scene: particles, springs, surfaces, and the metadata that names them.

    Particle arrays have n rows, tet arrays m, spring arrays s, triangle arrays t, interface arrays
    p, skin vertex arrays v, skin triangle arrays f; ``*_offsets`` have one entry per organ (per
    interface, per hard-tissue surface) plus one. Skin vertex k of organ i lies at
    ``sum_j skin_weights[k, j] * positions[skin_particles[k, j]]``, particles of organ i; its
    rest position ``skin_vertices[k]`` is that sum at the rest positions (to 1e-12 m).
    """

    frame_id: str
    gravity: np.ndarray                 # (3,) m/s^2, scene frame
    organs: list[OrganInfo]
    interfaces: list[InterfaceInfo]
    hard_names: list[str]
    rest_positions: np.ndarray          # (n, 3) float, m, scene frame
    masses: np.ndarray                  # (n,) float, kg (lumped, rho V_t / 4 per tet)
    fixed: np.ndarray                   # (n,) bool, held by hard tissue (anchors)
    particle_organ: np.ndarray          # (n,) int, organ index
    tets: np.ndarray                    # (m, 4) int, particle indices, positive volume
    springs: np.ndarray                 # (s, 2) int, structural springs = unique tet edges
    spring_stiffness: np.ndarray        # (s,) float, N/m (Lloyd 2007)
    spring_damping: np.ndarray          # (s,) float, N s/m
    spring_bending: np.ndarray          # (s,) float, N/rad (k^b = beta k l0)
    surface_triangles: np.ndarray       # (t, 3) int, particle indices, outward winding
    particle_offsets: np.ndarray
    tet_offsets: np.ndarray
    spring_offsets: np.ndarray
    triangle_offsets: np.ndarray
    interface_pairs: np.ndarray         # (p, 2) int, particle of organ a, particle of organ b
    interface_stiffness: np.ndarray     # (p,) float, N/m
    interface_damping: np.ndarray       # (p,) float, N s/m
    interface_bending: np.ndarray       # (p,) float, N/rad
    interface_attached: np.ndarray      # (p,) bool, True: pulls as well as pushes
    interface_offsets: np.ndarray
    hard_vertices: np.ndarray           # (h, 3) float, m, rigid hard-tissue surfaces
    hard_triangles: np.ndarray          # (g, 3) int, indices into hard_vertices
    hard_vertex_offsets: np.ndarray
    hard_triangle_offsets: np.ndarray
    skin_vertices: np.ndarray           # (v, 3) float, m, scene frame, skin rest positions
    skin_triangles: np.ndarray          # (f, 3) int, indices into skin_vertices, outward winding,
    #                                     each organ's part closed (watertight)
    skin_particles: np.ndarray          # (v, 4) int, particle indices: the corners of one tet
    skin_weights: np.ndarray            # (v, 4) float, barycentric, sum 1 (< 0 just outside)
    skin_vertex_offsets: np.ndarray
    skin_triangle_offsets: np.ndarray
    scene_name: str = ''
    source_hash: str = ''
    notes: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        for name, dtype in ARRAY_FIELDS.items():
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dtype=dtype))
        self.gravity = np.asarray(self.gravity, dtype=np.float64).reshape(3)

    @property
    def n_particles(self) -> int:
        return len(self.rest_positions)

    def organ_index(self, name: str) -> int:
        for i, organ in enumerate(self.organs):
            if organ.name == name:
                return i
        raise KeyError(f'no organ named {name!r}; organs are {[o.name for o in self.organs]}')

    def organ_slice(self, kind: str, organ: int) -> slice:
        """Range of organ ``organ`` in the arrays of ``kind``: particle, tet, spring, triangle,
        skin_vertex or skin_triangle."""
        offsets = getattr(self, f'{kind}_offsets')
        return slice(int(offsets[organ]), int(offsets[organ + 1]))

    def _metadata(self) -> dict:
        return {
            'format_version': FORMAT_VERSION,
            'frame_id': self.frame_id,
            'gravity': [float(g) for g in self.gravity],
            'organs': [dataclasses.asdict(o) for o in self.organs],
            'interfaces': [dataclasses.asdict(i) for i in self.interfaces],
            'hard_names': list(self.hard_names),
            'scene_name': self.scene_name,
            'source_hash': self.source_hash,
            'notes': list(self.notes),
        }

    @property
    def hash(self) -> str:
        """sha256 (hex) of the metadata and every array's dtype, shape and bytes."""
        h = hashlib.sha256(json.dumps(self._metadata(), sort_keys=True).encode())
        for name in ARRAY_FIELDS:
            a = getattr(self, name)
            h.update(f'{name}:{a.dtype.str}:{a.shape}'.encode())
            h.update(a.tobytes())
        return h.hexdigest()

    def to_bytes(self) -> bytes:
        """The model as the bytes of its .npz file (what :meth:`save` writes)."""
        meta = dict(self._metadata(), hash=self.hash)
        buffer = io.BytesIO()
        np.savez_compressed(buffer, metadata=np.array(json.dumps(meta, sort_keys=True)),
                            **{name: getattr(self, name) for name in ARRAY_FIELDS})
        return buffer.getvalue()

    def save(self, path: str | os.PathLike) -> str:
        """Write the model to ``path`` (.npz) atomically (no partial file is left); returns its
        hash."""
        path = Path(path)
        data = self.to_bytes()
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=path.name + '.', suffix='.tmp', dir=path.parent)
        try:
            with os.fdopen(fd, 'wb') as f:
                f.write(data)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return self.hash


def load(path: str | os.PathLike) -> TissueModel:
    """Read a model written by :meth:`TissueModel.save`; checks format version and hash."""
    try:
        with open(path, 'rb') as f:
            return _read(f, str(path))
    except OSError as exc:
        raise ModelFormatError(f'{path}: not a haptic_anatomy model file ({exc})') from exc


def from_bytes(data: bytes, name: str) -> TissueModel:
    """Read a model from the bytes of its .npz file (:meth:`TissueModel.to_bytes`); ``name``
    names it in errors."""
    return _read(io.BytesIO(data), name)


def _read(file: typing.BinaryIO, name: str) -> TissueModel:
    try:
        with np.load(file, allow_pickle=False) as data:
            meta = json.loads(str(data['metadata']))
            if not isinstance(meta, dict):
                raise ModelFormatError(f'{name}: not a haptic_anatomy model file (its metadata '
                                       f'is a JSON {type(meta).__name__}, not an object)')
            version = meta.get('format_version')
            if version != FORMAT_VERSION:
                raise ModelFormatError(
                    f'{name}: model format version {version}, this software reads version '
                    f'{FORMAT_VERSION}; rebuild it with `haptic-anatomy build-model`')
            arrays = {k: data[k] for k in ARRAY_FIELDS}
            model = TissueModel(
                frame_id=meta['frame_id'], gravity=np.array(meta['gravity']),
                organs=[OrganInfo(name=o['name'], material=Material(**o['material']),
                                  color=tuple(o['color']), notes=tuple(o['notes']))
                        for o in meta['organs']],
                interfaces=[InterfaceInfo(**dict(i, organs=tuple(i['organs'])))
                            for i in meta['interfaces']],
                hard_names=list(meta['hard_names']), **arrays, scene_name=meta['scene_name'],
                source_hash=meta['source_hash'], notes=list(meta['notes']))
    except (OSError, ValueError, KeyError, TypeError, EOFError, zipfile.BadZipFile) as exc:
        if isinstance(exc, ModelFormatError):
            raise
        raise ModelFormatError(f'{name}: not a haptic_anatomy model file ({exc})') from exc
    if model.hash != meta.get('hash'):
        raise ModelFormatError(f'{name}: content hash mismatch, the file is corrupt')
    return model
