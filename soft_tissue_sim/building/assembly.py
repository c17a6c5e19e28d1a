"""Assembling organs (tet meshes plus materials) into one :class:`~.model.TissueModel`."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from . import skin as sk, springs as sp
from .model import InterfaceInfo, Material, OrganInfo, TissueModel
from .surface import closed
from .tetmesh import boundary_triangles, check, orient


@dataclass
class OrganPart:
    """One soft organ ready for assembly.

    positions : (n, 3) float, m, scene frame
    tets : (m, 4) int
    fixed : (n,) bool, particles held by hard tissue
    skin_vertices : (v, 3) float, m, and skin_triangles : (f, 3) int, outward winding: the
        organ's skin (:mod:`.skin`), closed (:func:`.surface.closed`); None: its tet boundary
        subdivided once
    """

    name: str
    positions: np.ndarray
    tets: np.ndarray
    material: Material
    color: tuple[float, float, float] = (0.8, 0.3, 0.3)
    fixed: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)
    skin_vertices: np.ndarray | None = None
    skin_triangles: np.ndarray | None = None


@dataclass
class HardSurface:
    """Rigid hard tissue (bone): a triangle surface, m, scene frame."""

    name: str
    vertices: np.ndarray
    faces: np.ndarray


def interface_pairs(surface_a: np.ndarray, positions_a: np.ndarray, surface_b: np.ndarray,
                    positions_b: np.ndarray, capture_distance: float) -> np.ndarray:
    """Pair each surface particle of the smaller organ with the nearest surface particle of the
    other within ``capture_distance`` (the ends of the repulsive springs).

    surface_a, surface_b : (k,) int, indices of surface particles of each organ
    positions_a, positions_b : (n, 3) float, m
    returns : (p, 2) int, (index into organ a, index into organ b), sorted by the first column
    """
    swap = len(surface_a) > len(surface_b)
    small, small_pos, large, large_pos = ((surface_b, positions_b, surface_a, positions_a) if swap
                                          else (surface_a, positions_a, surface_b, positions_b))
    if len(small) == 0 or len(large) == 0:
        return np.zeros((0, 2), dtype=np.int64)
    distance, nearest = cKDTree(large_pos[large]).query(small_pos[small],
                                                         distance_upper_bound=capture_distance)
    hit = np.isfinite(distance)
    pairs = np.column_stack([small[hit], large[nearest[hit]]]).astype(np.int64)
    if swap:
        pairs = pairs[:, ::-1]
    return pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]


def _offsets(counts: list[int]) -> np.ndarray:
    return np.concatenate([[0], np.cumsum(counts, dtype=np.int64)]).astype(np.int64)


def _skin(part: OrganPart, positions: np.ndarray, tets: np.ndarray, boundary: np.ndarray,
          base: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """The skin of one organ bound to its tets (:func:`.skin.attach`).

    positions : (n, 3) float, m; tets : (m, 4) int, oriented; boundary : (t, 3) int, its
    outward boundary; base : index of the organ's first particle in the model
    returns : vertices (v, 3), triangles (f, 3) (indices into the organ's vertices), particles
        (v, 4) (model indices), weights (v, 4), notes
    """
    if part.skin_vertices is None:
        vertices, triangles = sk.subdivided_boundary(positions, boundary)
    else:
        vertices, triangles = part.skin_vertices, np.asarray(part.skin_triangles, np.int64)
        if not closed(trimesh.Trimesh(vertices, triangles, process=False)):
            raise ValueError(f'{part.name}: its skin is not one closed, outward-wound surface')
    particles, weights, vertices, notes = sk.attach(positions, tets, vertices)
    return vertices, triangles, particles + base, weights, notes


def assemble_model(parts: list[OrganPart], interfaces: list[InterfaceInfo],
                   hard: list[HardSurface], frame_id: str, gravity: np.ndarray,
                   scene_name: str = '', source_hash: str = '',
                   notes: list[str] | None = None) -> TissueModel:
    """Build the springs, masses, surfaces and skin mappings of every organ and the interface
    springs between them and return the model.

    gravity : (3,) float, m/s^2, scene frame
    """
    names = [p.name for p in parts]
    if len(set(names)) != len(names):
        raise ValueError(f'organ names must be unique, got {names}')
    positions, tets, edges, k, c, kb, tris, masses, fixed = ([] for _ in range(9))
    organ_ids, surfaces, skins, organ_notes = [], [], [], []
    base = 0
    for index, part in enumerate(parts):
        x = np.asarray(part.positions, dtype=np.float64)
        t = orient(x, part.tets)
        check(x, t, part.name)
        volumes = sp.tet_volumes(x, t)
        e, inverse = sp.tet_edges(t)
        stiffness = sp.lloyd_stiffness(volumes, inverse, len(e), part.material.youngs_modulus)
        m = sp.lumped_masses(volumes, t, len(x), part.material.density)
        if np.any(m <= 0):
            raise ValueError(f'{part.name}: {int(np.sum(m <= 0))} vertices belong to no '
                             'tetrahedron (compact the mesh first)')
        rest = np.linalg.norm(x[e[:, 1]] - x[e[:, 0]], axis=1)
        boundary = boundary_triangles(t)
        positions.append(x)
        tets.append(t + base)
        edges.append(e + base)
        k.append(stiffness)
        c.append(sp.damping_constants(stiffness, m, e, part.material.damping_ratio))
        kb.append(sp.bending_constants(stiffness, rest, part.material.bending_ratio))
        tris.append(boundary + base)
        masses.append(m)
        fixed.append(np.zeros(len(x), bool) if part.fixed is None else np.asarray(part.fixed, bool))
        organ_ids.append(np.full(len(x), index, dtype=np.int32))
        surfaces.append(np.unique(boundary))
        skins.append(_skin(part, x, t, boundary, base))
        organ_notes.append(tuple(part.notes) + tuple(skins[-1][4]))
        base += len(x)
    particle_offsets = _offsets([len(x) for x in positions])
    all_positions = np.concatenate(positions)
    all_masses = np.concatenate(masses)

    pairs, ik, ic, ikb, attached = [], [], [], [], []
    for info in interfaces:
        a, b = names.index(info.organs[0]), names.index(info.organs[1])
        local = interface_pairs(surfaces[a], positions[a], surfaces[b], positions[b],
                                info.capture_distance)
        glob = local + np.array([particle_offsets[a], particle_offsets[b]])
        stiffness = np.full(len(glob), float(info.stiffness))
        rest = np.linalg.norm(all_positions[glob[:, 1]] - all_positions[glob[:, 0]], axis=1)
        pairs.append(glob)
        ik.append(stiffness)
        ic.append(sp.damping_constants(stiffness, all_masses, glob, info.damping_ratio))
        ikb.append(sp.bending_constants(stiffness, rest, info.bending_ratio))
        attached.append(np.full(len(glob), info.attached))

    def cat(arrays: list[np.ndarray], shape: tuple[int, ...], dtype: type) -> np.ndarray:
        return np.concatenate(arrays).astype(dtype) if arrays else np.zeros(shape, dtype)

    return TissueModel(
        frame_id=frame_id, gravity=gravity,
        organs=[OrganInfo(p.name, p.material, tuple(float(v) for v in p.color), n)
                for p, n in zip(parts, organ_notes)],
        interfaces=list(interfaces), hard_names=[h.name for h in hard],
        rest_positions=all_positions, masses=all_masses, fixed=np.concatenate(fixed),
        particle_organ=np.concatenate(organ_ids), tets=np.concatenate(tets),
        springs=np.concatenate(edges), spring_stiffness=np.concatenate(k),
        spring_damping=np.concatenate(c), spring_bending=np.concatenate(kb),
        surface_triangles=np.concatenate(tris), particle_offsets=particle_offsets,
        tet_offsets=_offsets([len(t) for t in tets]),
        spring_offsets=_offsets([len(e) for e in edges]),
        triangle_offsets=_offsets([len(t) for t in tris]),
        interface_pairs=cat(pairs, (0, 2), np.int64),
        interface_stiffness=cat(ik, (0,), np.float64),
        interface_damping=cat(ic, (0,), np.float64),
        interface_bending=cat(ikb, (0,), np.float64),
        interface_attached=cat(attached, (0,), np.bool_),
        interface_offsets=_offsets([len(p) for p in pairs]),
        hard_vertices=cat([h.vertices for h in hard], (0, 3), np.float64),
        hard_triangles=cat([np.asarray(h.faces) + offset for h, offset in
                            zip(hard, _offsets([len(h.vertices) for h in hard]))],
                           (0, 3), np.int64),
        hard_vertex_offsets=_offsets([len(h.vertices) for h in hard]),
        hard_triangle_offsets=_offsets([len(h.faces) for h in hard]),
        skin_vertices=np.concatenate([s[0] for s in skins]),
        skin_triangles=np.concatenate([s[1] + offset for s, offset in
                                       zip(skins, _offsets([len(s[0]) for s in skins]))]),
        skin_particles=np.concatenate([s[2] for s in skins]),
        skin_weights=np.concatenate([s[3] for s in skins]),
        skin_vertex_offsets=_offsets([len(s[0]) for s in skins]),
        skin_triangle_offsets=_offsets([len(s[1]) for s in skins]),
        scene_name=scene_name, source_hash=source_hash, notes=list(notes or []))
