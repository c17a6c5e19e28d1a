"""The model builder (patent steps 1-3): scene YAML -> organ surfaces -> tets -> mass-spring model.

Organ sources: surface meshes (OBJ, STL, PLY, OFF), tetrahedral meshes (gmsh .msh, VTK/VTU),
labelled segmentation volumes (NIfTI, NRRD) and intensity CT volumes segmented classically
(:mod:`.segmentation`). Surfaces are tetrahedralised with gmsh at each organ's ``resolution``;
each soft organ also gets a finer skin from the same source surface (:mod:`.skin`).
Built models are cached by the content hash of the scene, its input files and the software
version (:func:`cache_dir`).

``haptic-anatomy build-model SCENE.yaml [-o MODEL.npz] [--json]``
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

from soft_tissue_sim import __version__
from soft_tissue_sim.errors import InputError
from soft_tissue_sim.units import UNITS

from . import anchors, scene as scene_mod, surface, tetmesh
from .assembly import HardSurface, OrganPart, assemble_model
from .model import FORMAT_VERSION, TissueModel, load
from .scene import Scene, SceneError, SourceSpec
from .springs import tet_volumes


def cache_dir() -> Path:
    """Folder of cached models: ``$HAPTIC_ANATOMY_CACHE``, else
    ``~/.cache/haptic_anatomy/models``."""
    env = os.environ.get('HAPTIC_ANATOMY_CACHE')
    return Path(env) if env else Path.home() / '.cache' / 'haptic_anatomy' / 'models'


def _cache_key(scene: Scene) -> str:
    return scene.content_hash(f'haptic_anatomy {__version__} model format {FORMAT_VERSION}')


class _Volumes:
    """The scene's volumes, each read (or generated) once."""

    def __init__(self, scene: Scene) -> None:
        self.specs = scene.volumes
        self.loaded: dict = {}

    def get(self, name: str):
        if name not in self.loaded:
            spec = self.specs[name]
            if spec.phantom is not None:
                from .phantom import abdominal_ct
                self.loaded[name] = abdominal_ct(voxel_size=spec.voxel_size,
                                                 seed=spec.phantom_seed).ct
            else:
                from .volume import load_volume
                self.loaded[name] = load_volume(spec.path)
        return self.loaded[name]


def _source_surface(source: SourceSpec, resolution: float, name: str,
                    volumes: _Volumes) -> tuple[trimesh.Trimesh, list[str]]:
    """Closed outward surface (m) of a mesh or volume source at the source's own detail: the
    repaired mesh, or the mask's smoothed marching-cubes surface."""
    if source.mesh is not None:
        return surface.load_surface(source.mesh, source.units, UNITS[source.units])
    from .volume import label_mask, mask_surface
    volume = volumes.get(source.volume)
    path = volumes.specs[source.volume].path
    where = f'{name} (volume {source.volume!r}' + (f': {path})' if path else ')')
    if source.label is not None:
        mask = label_mask(volume, source.label, where)
    else:
        from .segmentation import segment
        s = source.segment
        mask = segment(volume, s.window_hu, s.seed, s.closing_radius, s.opening_radius, where)
    return mask_surface(volume, mask, resolution, where)


def _organ_tets(spec, volumes: _Volumes
                ) -> tuple[np.ndarray, np.ndarray, trimesh.Trimesh | None, list[str]]:
    """Tet mesh (m) of one organ, its skin (None for a tet-mesh source: the assembly subdivides
    its boundary) and notes on how they were made.

    The surface the tets are made from is the source surface decimated toward half the
    resolution (gmsh remeshes it to the resolution); the skin is the same source surface
    decimated toward a third of it (never finer than the source).
    """
    source = spec.source
    if source.mesh is not None and source.mesh.suffix.lower() in tetmesh.TET_SUFFIXES:
        positions, tets = tetmesh.read(source.mesh)
        positions = positions * UNITS[source.units]
        surface.check_mesh_size(np.ptp(positions, axis=0), str(source.mesh), source.units)
        unused = len(positions) - len(np.unique(tets))
        positions, tets = tetmesh.compact(positions, tets)
        notes = [f'tet mesh read as is: {len(positions)} nodes, {len(tets)} tets']
        if unused:
            notes.append(f'dropped {unused} nodes used by no tet')
        return positions, tetmesh.orient(positions, tets), None, notes
    smooth, notes = _source_surface(source, spec.resolution, spec.name, volumes)
    mesh, tet_notes = surface.decimated(smooth, spec.resolution / 2.0, 'tet surface')
    skin, skin_notes = surface.decimated(smooth, spec.resolution / 3.0, 'skin')
    positions, tets = tetmesh.tetrahedralize(mesh.vertices, mesh.faces, spec.resolution, spec.name)
    return positions, tets, skin, notes + tet_notes + skin_notes


def build(scene: Scene) -> TissueModel:
    """Build the model of a validated scene (no cache)."""
    volumes = _Volumes(scene)
    hard, hard_meshes = [], {}
    for spec in scene.hard_tissue:
        smooth, _ = _source_surface(spec.source, spec.resolution, spec.name, volumes)
        mesh = surface.decimate(smooth, spec.resolution / 2.0)[0]
        hard.append(HardSurface(spec.name, np.asarray(mesh.vertices), np.asarray(mesh.faces)))
        hard_meshes[spec.name] = mesh
    parts = []
    for i, spec in enumerate(scene.organs):
        positions, tets, skin, notes = _organ_tets(spec, volumes)
        fixed = np.zeros(len(positions), dtype=bool)
        for j, anchor in enumerate(spec.anchors):
            held = anchors.select(anchor, positions, hard_meshes)
            if not held.any():
                raise SceneError(f'{scene.path}: organs[{i}].anchors[{j}] ({anchor.kind}) fixes '
                                 f'no particle of {spec.name!r}')
            fixed |= held
        parts.append(OrganPart(
            name=spec.name, positions=positions, tets=tets, material=spec.material,
            color=spec.color, fixed=fixed, notes=notes,
            skin_vertices=None if skin is None else np.asarray(skin.vertices),
            skin_triangles=None if skin is None else np.asarray(skin.faces)))
    return assemble_model(parts, list(scene.interfaces), hard, frame_id=scene.frame_id,
                          gravity=np.asarray(scene.gravity), scene_name=scene.name,
                          source_hash=_cache_key(scene), notes=_overlap_notes(parts))


def _overlap_notes(parts: list[OrganPart]) -> list[str]:
    """Say where one organ's surface particles lie inside another organ (overlapping meshes)."""
    notes = []
    surfaces = [trimesh.Trimesh(p.positions, tetmesh.boundary_triangles(
        tetmesh.orient(p.positions, p.tets)), process=False) for p in parts]
    for a, part in enumerate(parts):
        vertices = surfaces[a].vertices[np.unique(surfaces[a].faces)]
        for b, other in enumerate(parts):
            if a == b or not _boxes_overlap(surfaces[a].bounds, surfaces[b].bounds):
                continue
            inside = surfaces[b].contains(vertices)
            if inside.any():
                _, depth, _ = trimesh.proximity.closest_point(surfaces[b], vertices[inside])
                notes.append(f'{part.name}: {int(inside.sum())} surface particles lie inside '
                             f'{other.name} (overlap up to {1000 * depth.max():.1f} mm)')
    return notes


def _boxes_overlap(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.all(a[0] <= b[1]) and np.all(b[0] <= a[1]))


def model_for_scene(path: str | os.PathLike, use_cache: bool = True) -> TissueModel:
    """The model of a scene file, from the cache when its content hash is there."""
    model, _ = _model_and_origin(scene_mod.load(path), use_cache)
    return model


def _model_and_origin(scene: Scene, use_cache: bool) -> tuple[TissueModel, bool]:
    cached = cache_dir() / f'{_cache_key(scene)}.npz'
    if use_cache and cached.is_file():
        try:
            return load(cached), True
        except ValueError:
            cached.unlink(missing_ok=True)  # a corrupt cache entry is rebuilt
    model = build(scene)
    if use_cache:
        try:
            model.save(cached)
        except OSError as exc:  # an unwritable cache costs the next build's speed, nothing else
            model.notes.append(f'not cached: cannot write {cached} ({exc.strerror})')
    return model, False


def summary(model: TissueModel) -> dict:
    """The build summary of the issue: per organ and per interface counts, and the model hash."""
    organs = []
    for i, organ in enumerate(model.organs):
        p, t = model.organ_slice('particle', i), model.organ_slice('tet', i)
        organs.append({
            'name': organ.name,
            'particles': p.stop - p.start,
            'tets': t.stop - t.start,
            'springs': int(model.spring_offsets[i + 1] - model.spring_offsets[i]),
            'surface_triangles': int(model.triangle_offsets[i + 1] - model.triangle_offsets[i]),
            'skin_vertices': int(model.skin_vertex_offsets[i + 1] - model.skin_vertex_offsets[i]),
            'skin_triangles': int(model.skin_triangle_offsets[i + 1]
                                  - model.skin_triangle_offsets[i]),
            'volume_m3': float(tet_volumes(model.rest_positions, model.tets[t]).sum()),
            'mass_kg': float(model.masses[p].sum()),
            'fixed': int(model.fixed[p].sum()),
            'notes': list(organ.notes),
        })
    interfaces = [{'organs': list(info.organs),
                   'pairs': int(model.interface_offsets[i + 1] - model.interface_offsets[i]),
                   'attached': info.attached}
                  for i, info in enumerate(model.interfaces)]
    return {'scene': model.scene_name, 'frame_id': model.frame_id,
            'particles': model.n_particles, 'organs': organs, 'interfaces': interfaces,
            'hard_tissue': list(model.hard_names), 'notes': list(model.notes),
            'hash': model.hash}


def _print_summary(info: dict, out) -> None:
    print(f"scene {info['scene']!r}: {info['particles']} particles, frame {info['frame_id']!r}, "
          f"model {info['hash'][:16]}", file=out)
    for o in info['organs']:
        print(f"  {o['name']:<12} {o['particles']:>6} particles {o['tets']:>7} tets "
              f"{o['springs']:>7} springs {o['surface_triangles']:>6} surface triangles "
              f"{1e6 * o['volume_m3']:>8.1f} cm^3 {o['mass_kg']:>7.3f} kg "
              f"{o['fixed']:>5} fixed", file=out)
        print(f"  {'':<12} skin {o['skin_vertices']:>6} vertices {o['skin_triangles']:>7} "
              'triangles', file=out)
        for note in o['notes']:
            print(f'      - {note}', file=out)
    for i in info['interfaces']:
        kind = 'attached' if i['attached'] else 'contact only'
        print(f"  interface {i['organs'][0]}-{i['organs'][1]}: {i['pairs']} repulsive springs "
              f"({kind})", file=out)
    if info['hard_tissue']:
        print(f"  hard tissue: {', '.join(info['hard_tissue'])}", file=out)
    for note in info['notes']:
        print(f'  - {note}', file=out)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument('scene', type=Path, help='scene YAML file')
    parser.add_argument('-o', '--output', type=Path, help='write the model (.npz) here')
    parser.add_argument('--json', action='store_true', help='print the summary as JSON')
    parser.add_argument('--no-cache', action='store_true', help='rebuild even if cached')


def run(args: argparse.Namespace) -> int:
    start = time.perf_counter()
    model, from_cache = _model_and_origin(scene_mod.load(args.scene), not args.no_cache)
    if args.output is not None:
        try:
            model.save(args.output)
        except OSError as exc:
            raise InputError(f'{args.output}: cannot write the model ({exc.strerror})') from exc
    info = summary(model)
    info['seconds'] = round(time.perf_counter() - start, 3)
    info['from_cache'] = from_cache
    if args.json:
        json.dump(info, sys.stdout, indent=2)
        print()
    else:
        _print_summary(info, sys.stdout)
        origin = 'from cache' if from_cache else 'built'
        print(f"{origin} in {info['seconds']:.2f} s"
              + (f'; written to {args.output}' if args.output else ''))
    return 0
