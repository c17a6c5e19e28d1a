"""Organ surfaces: loading triangle meshes, repairing what can safely be repaired, decimating.

Real organ meshes come broken: unknown units, inward normals, junk components, small holes,
duplicate faces. :func:`load_surface` repairs these and says so; what it cannot repair (a large
opening, a non-manifold surface, an implausible size) is refused with a :class:`SurfaceError` that
names the file and the problem.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import trimesh

from soft_tissue_sim.errors import InputError, file_problem

SURFACE_SUFFIXES = ('.obj', '.stl', '.ply', '.off')

#: Largest extent of a plausible organ or bone surface, m.
ORGAN_SIZE_RANGE = (0.005, 0.6)

#: A component with fewer faces than this fraction of the largest one is junk.
JUNK_FRACTION = 0.01

#: A hole is filled only if its boundary loop is shorter than this fraction of the bounding-box
#: diagonal; larger openings are refused (the organ is not closed).
HOLE_FRACTION = 0.1

#: Quadric decimation leaves triangles less regular than equilateral: this many times the
#: equilateral face count gives the requested mean edge (measured on organ masks: 1.4).
FACE_FACTOR = 1.4


class SurfaceError(InputError):
    """A surface mesh that cannot be turned into a closed organ surface."""


def check_size(extents: np.ndarray, name: str, how: str, advice: str) -> None:
    """Refuse a surface whose size, in metres, is implausible for an organ or a bone.

    extents : (3,) float, m, of its axis-aligned bounding box
    name : the file or source; how : how its coordinates became metres, e.g.
        ``"in the stated units ('mm')"``; advice : what to change
    """
    size = float(np.max(extents))
    low, high = ORGAN_SIZE_RANGE
    if not low <= size <= high:
        raise SurfaceError(f'{name}: {size:.4g} m across {how}, not plausible for an organ '
                           f'({low} to {high} m); {advice}')


def check_mesh_size(extents: np.ndarray, name: str, units: str) -> None:
    """:func:`check_size` of a mesh file read in the scene's ``units``.

    extents : (3,) float, m
    """
    check_size(extents, name, f'in the stated units ({units!r})', 'state its units (m, cm or mm)')


def _fill_loop(mesh: trimesh.Trimesh, loop: np.ndarray) -> None:
    """Close one boundary loop with a fan around its centroid (new vertex), in place.

    ``loop`` follows the direction of its edges in their faces, so the fan runs the other way.
    """
    centre = len(mesh.vertices)
    vertices = np.vstack([mesh.vertices, mesh.vertices[loop].mean(axis=0)])
    fan = np.column_stack([np.roll(loop, -1), loop, np.full(len(loop), centre)])
    mesh.vertices, mesh.faces = vertices, np.vstack([mesh.faces, fan])


def _boundary_loops(mesh: trimesh.Trimesh) -> list[np.ndarray]:
    """Ordered vertex loops of the open boundary; raises if the boundary is not simple loops."""
    edges = mesh.edges[trimesh.grouping.group_rows(mesh.edges_sorted, require_count=1)]
    if len(edges) == 0:
        return []
    successor = {}
    for a, b in edges:
        if a in successor:
            raise ValueError('boundary vertex shared by two openings')
        successor[int(a)] = int(b)
    loops, seen = [], set()
    for start in successor:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            if v not in successor:
                raise ValueError('open boundary chain')
            v = successor[v]
        loops.append(np.array(loop))
    return loops


def repair(mesh: trimesh.Trimesh, name: str) -> tuple[trimesh.Trimesh, list[str]]:
    """Make ``mesh`` one closed, consistently outward-wound surface, or refuse.

    Drops junk components, fills small holes, fixes winding and normal direction.
    returns : the repaired mesh and notes saying what was done
    """
    notes: list[str] = []
    mesh = mesh.copy()
    mesh.merge_vertices()
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.update_faces(mesh.unique_faces())
    mesh.remove_unreferenced_vertices()
    if len(mesh.faces) == 0:
        raise SurfaceError(f'{name}: the mesh has no faces')
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        largest = max(len(p.faces) for p in parts)
        junk = [p for p in parts if len(p.faces) < JUNK_FRACTION * largest]
        kept = [p for p in parts if len(p.faces) >= JUNK_FRACTION * largest]
        if len(kept) > 1:
            raise SurfaceError(f'{name}: the mesh has {len(kept)} large separate components; '
                               'give each organ its own file')
        notes.append(f'dropped {len(junk)} small components '
                     f'({sum(len(p.faces) for p in junk)} faces)')
        mesh = kept[0]
    if not mesh.is_watertight:
        try:
            loops = _boundary_loops(mesh)
        except ValueError as exc:
            raise SurfaceError(f'{name}: the surface is open and not repairable ({exc})') from exc
        diagonal = float(np.linalg.norm(mesh.extents))
        for loop in loops:
            perimeter = float(np.linalg.norm(
                mesh.vertices[loop] - mesh.vertices[np.roll(loop, -1)], axis=1).sum())
            if perimeter > HOLE_FRACTION * diagonal:
                raise SurfaceError(
                    f'{name}: the surface has an opening of perimeter {perimeter:.4g} m, too '
                    'large to close safely; close the surface before import')
        for loop in loops:
            _fill_loop(mesh, loop)
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
        notes.append(f'filled {len(loops)} hole(s) '
                     f'({", ".join(str(len(loop)) for loop in loops)} boundary edges)')
    if not mesh.is_watertight:
        raise SurfaceError(f'{name}: the surface is not closed (non-manifold edges) and could '
                           'not be repaired')
    if not mesh.is_winding_consistent:
        trimesh.repair.fix_winding(mesh)
        notes.append('made triangle winding consistent')
    if mesh.volume < 0:
        mesh.invert()
        notes.append('normals pointed inward: flipped')
    return mesh, notes


def load_surface(path: str | os.PathLike, units: str, scale: float
                 ) -> tuple[trimesh.Trimesh, list[str]]:
    """Read a surface mesh file (OBJ, STL, PLY, OFF), repair it and convert it to metres.

    units : the unit stated in the scene (for messages); scale : metres per file unit
    returns : closed outward surface in metres, and notes of what was repaired
    """
    path = Path(path)
    if path.suffix.lower() not in SURFACE_SUFFIXES:
        raise SurfaceError(f'{path}: not a surface mesh format ({", ".join(SURFACE_SUFFIXES)})')
    problem = file_problem(path)
    if problem:
        raise SurfaceError(f'{path}: {problem}')
    try:
        mesh = trimesh.load(path, force='mesh', process=False)
    except Exception as exc:  # trimesh's loaders raise many types for broken files
        raise SurfaceError(f'{path}: cannot read the mesh ({exc})') from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise SurfaceError(f'{path}: the file holds no triangles')
    if not np.all(np.isfinite(mesh.vertices)):
        raise SurfaceError(f'{path}: the mesh has non-finite vertex coordinates')
    mesh.apply_scale(scale)
    check_mesh_size(mesh.extents, str(path), units)
    return repair(mesh, str(path))


def closed(mesh: trimesh.Trimesh) -> bool:
    """Watertight, consistently wound outward, one piece."""
    return (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
            and mesh.body_count == 1)


def decimate(mesh: trimesh.Trimesh, edge: float) -> tuple[trimesh.Trimesh, bool]:
    """Quadric decimation (fast_simplification) to a mean edge of about ``edge`` (m).

    A closed surface of area A with equilateral faces of edge e has A / (sqrt(3)/4 e^2) faces.
    A gentle setting (``agg=1.5``) is as fast here as the default (7) and still reaches the
    face count, with far fewer slivers and no folded faces on the phantom's organs (the default
    folds a few dozen faces of the liver by over 90 degrees). A result that is not closed (see
    :func:`closed`; decimation now and then pinches an edge into four faces) is retried
    gentler, then with more faces.
    returns : the mesh (the input itself if it is already coarse enough or no attempt stayed
        closed), and False if decimation was needed but no attempt stayed closed
    """
    import fast_simplification

    target = int(FACE_FACTOR * mesh.area / (np.sqrt(3.0) / 4.0 * edge ** 2))
    if target >= len(mesh.faces):
        return mesh, True
    for count, aggressiveness in ((target, 1.5), (target, 1.0), (2 * target, 1.0),
                                  (4 * target, 1.0)):
        if count >= len(mesh.faces):
            break
        points, faces = fast_simplification.simplify(
            np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64),
            target_count=count, agg=aggressiveness)
        result = trimesh.Trimesh(points, faces, process=True)
        if closed(result):
            return result, True
    return mesh, False


def decimated(mesh: trimesh.Trimesh, edge: float, what: str) -> tuple[trimesh.Trimesh, list[str]]:
    """:func:`decimate` toward a mean edge of about ``edge`` (m), and a note of the result.

    what : what the result is for, first word of the note (``'tet surface'``, ``'skin'``)
    returns : the (closed) mesh and one note: faces before and after, mean edge, enclosed volume
    """
    result, stayed_closed = decimate(mesh, edge)
    if not stayed_closed:
        done = 'decimation would have opened the surface: kept undecimated'
    elif len(result.faces) < len(mesh.faces):
        done = f'decimated from {len(mesh.faces)} to {len(result.faces)} faces'
    else:
        done = f'not decimated (already coarse enough: {len(mesh.faces)} faces)'
    return result, [f'{what}: {done} (mean edge {result.edges_unique_length.mean() * 1e3:.2f} '
                    f'mm), enclosed volume {result.volume * 1e6:.1f} mL']
