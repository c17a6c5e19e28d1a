"""Scene description (YAML): which organs, from which data, with which materials and anchors.

A scene is data, not code. Relative paths resolve against the scene file. Every length is in
metres and every point in the scene frame unless a field says otherwise (``units`` of a mesh).
A scene that is missing a field, or has a mistyped or unknown one, is refused with a
:class:`SceneError` that names the field (``organs[1].material.E``).

Example (see ``config/scenes/default.yaml`` for the built-in scene)::

    name: my_scene
    frame_id: scene
    gravity: [0.0, -9.8, 0.0]          # m/s^2, scene frame
    volumes:
      ct: {path: abdomen.nii.gz}       # or {phantom: abdominal_ct}
    organs:
      - name: liver
        source: {volume: ct, segment: {window_hu: [70, 140], seed: [0.05, 0.0, 0.1]}}
        # or {volume: labels, label: 5}, or {mesh: liver.stl, units: mm}
        material: {E: 5000, rho: 1060, zeta: 0.1, beta: 0.0}
        resolution: 0.008              # target tet edge, m
        anchors:
          - {plane: {point: [0, 0, 0.2], normal: [0, 0, 1]}, distance: 0.01}
          - {box: {min: [..], max: [..]}}
          - {hard_tissue: spine, distance: 0.01}
    hard_tissue:
      - name: spine
        source: {volume: ct, segment: {window_hu: [250, 3000], seed: [0, -0.08, 0.1]}}
    interfaces:
      - {organs: [gallbladder, liver], capture_distance: 0.004, stiffness: 200, attached: true}
"""
from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from soft_tissue_sim.errors import InputError, file_problem, number_text_hint, yaml_problem
from soft_tissue_sim.units import UNITS

from .model import InterfaceInfo, Material
from .phantom import VOXEL_SIZE_RANGE

PHANTOMS = ('abdominal_ct',)


class SceneError(InputError):
    """A scene file that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class SegmentSpec:
    """Classical intensity segmentation of a CT volume (see :mod:`.segmentation`).

    window_hu : (low, high) Hounsfield units; seed : (3,) m, world point inside the organ
    closing_radius, opening_radius : m, morphological clean-up (0: none)
    """

    window_hu: tuple[float, float]
    seed: tuple[float, float, float]
    closing_radius: float = 0.0
    opening_radius: float = 0.0


@dataclass(frozen=True)
class SourceSpec:
    """Where an organ's geometry comes from: exactly one of ``mesh`` or ``volume``.

    mesh : path of a surface (.obj .stl .ply .off) or tet mesh (.msh .vtk .vtu); units : its unit
    volume : name of an entry of ``volumes``, with either ``label`` or ``segment``
    """

    mesh: Path | None = None
    units: str = 'm'
    volume: str | None = None
    label: int | None = None
    segment: SegmentSpec | None = None


@dataclass(frozen=True)
class VolumeSpec:
    """A CT/MRI or label volume: a file (NIfTI, NRRD) or a built-in phantom."""

    name: str
    path: Path | None = None
    phantom: str | None = None
    phantom_seed: int = 0
    voxel_size: float = 0.0015


@dataclass(frozen=True)
class AnchorSpec:
    """Particles fixed to hard tissue: near a plane, inside a box, or near a hard-tissue surface.

    distance : m; particles within it of the plane or hard-tissue surface are fixed
    """

    kind: str  # 'plane', 'box' or 'hard_tissue'
    point: tuple[float, float, float] | None = None
    normal: tuple[float, float, float] | None = None
    box_min: tuple[float, float, float] | None = None
    box_max: tuple[float, float, float] | None = None
    hard_tissue: str | None = None
    distance: float = 0.0


@dataclass(frozen=True)
class OrganSpec:
    name: str
    source: SourceSpec
    material: Material
    resolution: float
    color: tuple[float, float, float]
    anchors: tuple[AnchorSpec, ...] = ()


@dataclass(frozen=True)
class HardTissueSpec:
    name: str
    source: SourceSpec
    resolution: float


@dataclass(frozen=True)
class Scene:
    path: Path
    name: str
    frame_id: str
    gravity: tuple[float, float, float]
    volumes: dict[str, VolumeSpec]
    organs: tuple[OrganSpec, ...]
    hard_tissue: tuple[HardTissueSpec, ...]
    interfaces: tuple[InterfaceInfo, ...]
    raw: dict = field(repr=False, default_factory=dict)

    def input_files(self) -> list[Path]:
        """Every data file the scene reads, in a fixed order (for the cache key)."""
        files = [v.path for v in self.volumes.values() if v.path is not None]
        files += [s.source.mesh for s in (*self.organs, *self.hard_tissue)
                  if s.source.mesh is not None]
        return sorted(set(files))

    def content_hash(self, software_version: str) -> str:
        """sha256 of the scene's content, every input file's bytes and the software version."""
        h = hashlib.sha256(software_version.encode())
        h.update(json.dumps(self.raw, sort_keys=True, default=str).encode())
        for path in self.input_files():
            h.update(str(path.name).encode())
            with open(path, 'rb') as f:
                for block in iter(lambda: f.read(1 << 20), b''):
                    h.update(block)
        return h.hexdigest()


class _Fields:
    """Typed access to one mapping of the YAML, naming the field in every error."""

    def __init__(self, data: Any, where: str, file: Path) -> None:
        if not isinstance(data, dict):
            raise SceneError(f'{file}: {where or "the scene"} must be a mapping, '
                             f'got {type(data).__name__}')
        for key in data:
            if not isinstance(key, str):
                raise SceneError(f'{file}: {where or "the scene"}: the name {key!r} is not a '
                                 'text (names are words: quote a number)')
        self.data, self.where, self.file, self.used = data, where, file, set()

    def _name(self, key: str) -> str:
        return f'{self.where}.{key}' if self.where else key

    def error(self, key: str, message: str) -> SceneError:
        return SceneError(f'{self.file}: {self._name(key)}: {message}')

    def has(self, key: str) -> bool:
        return key in self.data

    def get(self, key: str, default: Any = ..., ) -> Any:
        self.used.add(key)
        if key not in self.data:
            if default is ...:
                raise self.error(key, 'missing required field')
            return default
        return self.data[key]

    def number(self, key: str, default: Any = ..., low: float = -math.inf,
               high: float = math.inf, positive: bool = False) -> float:
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f'must be a number, got {value!r}{number_text_hint(value)}')
        value = float(value)
        if not math.isfinite(value) or not low <= value <= high or (positive and value <= 0):
            bound = 'a positive number' if positive else f'in [{low}, {high}]'
            raise self.error(key, f'must be {bound}, got {value!r}')
        return value

    def vector(self, key: str, size: int = 3, default: Any = ...) -> tuple[float, ...]:
        value = self.get(key, default)
        if (not isinstance(value, (list, tuple)) or len(value) != size
                or not all(isinstance(v, (int, float)) and not isinstance(v, bool)
                           and math.isfinite(v) for v in value)):
            raise self.error(key, f'must be a list of {size} finite numbers, got {value!r}')
        return tuple(float(v) for v in value)

    def string(self, key: str, default: Any = ...) -> str:
        value = self.get(key, default)
        if not isinstance(value, str) or not value:
            raise self.error(key, f'must be a non-empty string, got {value!r}')
        return value

    def boolean(self, key: str, default: Any = ...) -> bool:
        value = self.get(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f'must be true or false, got {value!r}')
        return value

    def child(self, key: str, default: Any = ...) -> '_Fields':
        return _Fields(self.get(key, default), self._name(key), self.file)

    def items(self, key: str) -> list['_Fields']:
        value = self.get(key, [])
        if not isinstance(value, list):
            raise self.error(key, f'must be a list, got {type(value).__name__}')
        return [_Fields(v, f'{self._name(key)}[{i}]', self.file) for i, v in enumerate(value)]

    def done(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise self.error(unknown[0], f'unknown field (expected one of {sorted(self.used)})')


def _path(f: _Fields, key: str, base: Path) -> Path:
    path = (base / f.string(key)).resolve()
    problem = file_problem(path)
    if problem:
        raise f.error(key, f'{problem}: {path}')
    return path


def _source(f: _Fields, base: Path, volumes: dict[str, VolumeSpec]) -> SourceSpec:
    if f.has('mesh') == f.has('volume'):
        raise f.error('mesh', 'give exactly one of `mesh` (a file) or `volume` (a volume name)')
    if f.has('mesh'):
        mesh = _path(f, 'mesh', base)
        units = f.string('units', 'm')
        if units not in UNITS:
            raise f.error('units', f'must be one of {sorted(UNITS)}, got {units!r}')
        f.done()
        return SourceSpec(mesh=mesh, units=units)
    volume = f.string('volume')
    if volume not in volumes:
        raise f.error('volume', f'no volume named {volume!r}; volumes are {sorted(volumes)}')
    if f.has('label') == f.has('segment'):
        raise f.error('label', 'a volume source needs exactly one of `label` (a label value) or '
                      '`segment` (intensity segmentation)')
    if f.has('label'):
        label = f.get('label')
        if isinstance(label, bool) or not isinstance(label, int) or label <= 0:
            raise f.error('label', f'must be a positive integer, got {label!r}')
        f.done()
        return SourceSpec(volume=volume, label=label)
    s = f.child('segment')
    window = s.vector('window_hu', 2)
    if window[0] >= window[1]:
        raise s.error('window_hu', f'low must be below high, got {list(window)}')
    segment = SegmentSpec(window_hu=window, seed=s.vector('seed'),
                          closing_radius=s.number('closing_radius', 0.0, 0.0, 0.05),
                          opening_radius=s.number('opening_radius', 0.0, 0.0, 0.05))
    s.done()
    f.done()
    return SourceSpec(volume=volume, segment=segment)


def _anchor(f: _Fields) -> AnchorSpec:
    kinds = [k for k in ('plane', 'box', 'hard_tissue') if f.has(k)]
    if len(kinds) != 1:
        raise f.error('plane', 'an anchor needs exactly one of `plane`, `box` or `hard_tissue`')
    if kinds[0] == 'plane':
        p = f.child('plane')
        anchor = AnchorSpec('plane', point=p.vector('point'), normal=p.vector('normal'),
                            distance=f.number('distance', low=0.0, high=1.0))
        if math.hypot(*anchor.normal) == 0:
            raise p.error('normal', 'must not be the zero vector')
        p.done()
    elif kinds[0] == 'box':
        b = f.child('box')
        anchor = AnchorSpec('box', box_min=b.vector('min'), box_max=b.vector('max'))
        if not all(lo < hi for lo, hi in zip(anchor.box_min, anchor.box_max)):
            raise b.error('min', 'must be below `max` on every axis')
        b.done()
    else:
        anchor = AnchorSpec('hard_tissue', hard_tissue=f.string('hard_tissue'),
                            distance=f.number('distance', low=0.0, high=1.0))
    f.done()
    return anchor


def parse(data: Any, path: Path) -> Scene:
    """Validate scene data read from ``path`` (used for error messages and relative paths)."""
    base = path.parent
    top = _Fields(data, '', path)
    volumes: dict[str, VolumeSpec] = {}
    vol_fields = top.child('volumes', {})
    for name in list(vol_fields.data):
        v = vol_fields.child(name)
        if v.has('path') == v.has('phantom'):
            raise v.error('path', 'give exactly one of `path` (NIfTI/NRRD file) or `phantom`')
        if v.has('phantom'):
            phantom = v.string('phantom')
            if phantom not in PHANTOMS:
                raise v.error('phantom', f'must be one of {list(PHANTOMS)}, got {phantom!r}')
            volumes[name] = VolumeSpec(name, phantom=phantom,
                                       phantom_seed=int(v.number('seed', 0, 0, 2**31)),
                                       voxel_size=v.number('voxel_size', 0.0015, *VOXEL_SIZE_RANGE))
        else:
            volumes[name] = VolumeSpec(name, path=_path(v, 'path', base))
        v.done()
    vol_fields.used = set(vol_fields.data)
    vol_fields.done()

    hard = []
    for h in top.items('hard_tissue'):
        hard.append(HardTissueSpec(name=h.string('name'),
                                   source=_source(h.child('source'), base, volumes),
                                   resolution=h.number('resolution', 0.005, 0.0005, 0.1)))
        h.done()

    organs = []
    for o in top.items('organs'):
        m = o.child('material')
        material = Material(youngs_modulus=m.number('E', low=1.0, high=1e9),
                            density=m.number('rho', low=100.0, high=5000.0),
                            damping_ratio=m.number('zeta', low=0.0, high=10.0),
                            bending_ratio=m.number('beta', 0.0, low=0.0, high=100.0))
        m.done()
        color = o.vector('color', 3, (0.8, 0.3, 0.3))
        if not all(0.0 <= c <= 1.0 for c in color):
            raise o.error('color', f'components must be in [0, 1], got {list(color)}')
        organs.append(OrganSpec(
            name=o.string('name'), source=_source(o.child('source'), base, volumes),
            material=material, resolution=o.number('resolution', low=0.0005, high=0.1),
            color=color, anchors=tuple(_anchor(a) for a in o.items('anchors'))))
        o.done()
    if not organs:
        raise top.error('organs', 'a scene needs at least one organ')
    names = [o.name for o in organs] + [h.name for h in hard]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise top.error('organs', f'names must be unique, repeated: {duplicates}')
    hard_names = {h.name for h in hard}
    for i, organ in enumerate(organs):
        for j, anchor in enumerate(organ.anchors):
            if anchor.kind == 'hard_tissue' and anchor.hard_tissue not in hard_names:
                raise SceneError(f'{path}: organs[{i}].anchors[{j}].hard_tissue: no hard tissue '
                                 f'named {anchor.hard_tissue!r}')

    interfaces = []
    organ_names = [o.name for o in organs]
    for f in top.items('interfaces'):
        pair = f.get('organs')
        if (not isinstance(pair, list) or len(pair) != 2 or pair[0] == pair[1]
                or not all(p in organ_names for p in pair)):
            raise f.error('organs', f'must name two different organs of {organ_names}, '
                          f'got {pair!r}')
        interfaces.append(InterfaceInfo(
            organs=(pair[0], pair[1]),
            capture_distance=f.number('capture_distance', low=0.0, high=0.05, positive=True),
            stiffness=f.number('stiffness', low=0.0, high=1e7, positive=True),
            damping_ratio=f.number('zeta', 0.5, 0.0, 10.0),
            bending_ratio=f.number('beta', 0.0, 0.0, 100.0),
            attached=f.boolean('attached', False)))
        f.done()

    gravity = top.vector('gravity', 3, (0.0, 0.0, -9.8))
    scene = Scene(path=path, name=top.string('name', path.stem),
                  frame_id=top.string('frame_id', 'scene'), gravity=gravity, volumes=volumes,
                  organs=tuple(organs), hard_tissue=tuple(hard), interfaces=tuple(interfaces),
                  raw=data)
    top.done()
    return scene


def load(path: str | Path) -> Scene:
    """Read and validate a scene YAML file."""
    path = Path(path).resolve()
    try:
        text = path.read_text(encoding='utf-8')
    except OSError as exc:
        raise SceneError(f'{path}: cannot read the scene file ({exc.strerror})') from exc
    except UnicodeDecodeError as exc:
        raise SceneError(f'{path}: not a YAML text file (byte {exc.start} is not UTF-8)') from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SceneError(f'{path}: not valid YAML {yaml_problem(exc)}') from exc
    except RecursionError:
        raise SceneError(f'{path}: not a scene: its YAML nests too deep') from None
    return parse(data, path)
