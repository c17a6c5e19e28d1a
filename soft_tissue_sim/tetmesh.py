"""Tetrahedral meshes: reading them, making them from closed surfaces, and their boundary.

Tetrahedralisation uses gmsh (GPL-2.0-or-later, https://gmsh.info) through its Python API: its 3-D
Delaunay mesher is deterministic with one thread, so a scene built twice gives the same model.
Reading uses gmsh for .msh files (every version, including SOFA's gmsh v1 files) and meshio (MIT)
for VTK/VTU.
"""
from __future__ import annotations

import contextlib
import math
import os
import threading
from pathlib import Path
from typing import Iterator

import numpy as np

from .errors import InputError
from .springs import tet_volumes

TET_SUFFIXES = ('.msh', '.vtk', '.vtu')

#: The gmsh API keeps global state; one caller at a time.
_GMSH_LOCK = threading.Lock()

_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


class TetMeshError(InputError):
    """A tetrahedral mesh that cannot be used (empty, degenerate, unreadable)."""


def orient(positions: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Tets reordered so that every signed volume is positive.

    positions : (n, 3) float; tets : (m, 4) int
    returns : (m, 4) int
    """
    tets = np.array(tets, dtype=np.int64, copy=True)
    negative = tet_volumes(positions, tets) < 0
    tets[negative, 2], tets[negative, 3] = tets[negative, 3], tets[negative, 2].copy()
    return tets


def compact(positions: np.ndarray, tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop vertices that no tet uses and renumber.

    returns : positions (n', 3), tets (m, 4)
    """
    used, inverse = np.unique(tets, return_inverse=True)
    return positions[used], inverse.reshape(tets.shape).astype(np.int64)


def boundary_triangles(tets: np.ndarray) -> np.ndarray:
    """Faces that belong to one tet only, wound outward (for positively oriented tets).

    tets : (m, 4) int, oriented by :func:`orient`
    returns : (t, 3) int, sorted by their smallest vertex so the result is deterministic
    """
    faces = tets[:, _TET_FACES].reshape(-1, 3)
    keys = np.sort(faces, axis=1)
    _, index, counts = np.unique(keys, axis=0, return_index=True, return_counts=True)
    return faces[np.sort(index[counts == 1])]


def check(positions: np.ndarray, tets: np.ndarray, name: str) -> None:
    """Raise :class:`TetMeshError` naming ``name`` if the mesh is empty, non-finite or degenerate."""
    if len(tets) == 0:
        raise TetMeshError(f'{name}: the tetrahedral mesh is empty')
    if not np.all(np.isfinite(positions)):
        raise TetMeshError(f'{name}: the tetrahedral mesh has non-finite vertex coordinates')
    if tets.min() < 0 or tets.max() >= len(positions):
        raise TetMeshError(f'{name}: tets index vertices that do not exist')
    volumes = np.abs(tet_volumes(positions, tets))
    scale = np.ptp(positions, axis=0).max() ** 3
    degenerate = volumes <= 1e-12 * scale
    if degenerate.all():
        raise TetMeshError(f'{name}: every tetrahedron is degenerate (zero volume)')
    if degenerate.any():
        raise TetMeshError(f'{name}: {int(degenerate.sum())} of {len(tets)} tetrahedra have '
                           'zero volume')


@contextlib.contextmanager
def _gmsh(failure: str) -> Iterator:
    """The gmsh API, initialised quiet for one caller at a time; its errors become
    :class:`TetMeshError` with ``failure`` as the message."""
    import gmsh
    with _GMSH_LOCK:
        gmsh.initialize(readConfigFiles=False)
        try:
            gmsh.option.setNumber('General.Terminal', 0)
            yield gmsh
        except TetMeshError:
            raise
        except Exception as exc:  # gmsh raises plain Exception
            raise TetMeshError(f'{failure} ({exc})') from exc
        finally:
            gmsh.finalize()


def _gmsh_tets() -> tuple[np.ndarray, np.ndarray]:
    """Nodes (n, 3) and linear tets (m, 4), as row indices, of the current gmsh model."""
    import gmsh
    tags, coords, _ = gmsh.model.mesh.getNodes()
    _, nodes = gmsh.model.mesh.getElementsByType(4)
    if len(tags) == 0:
        return np.zeros((0, 3)), np.zeros((0, 4), dtype=np.int64)
    lookup = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    lookup[tags.astype(np.int64)] = np.arange(len(tags))
    return coords.reshape(-1, 3), lookup[nodes.astype(np.int64)].reshape(-1, 4)


def read(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Read a tetrahedral mesh file (.msh any gmsh version, .vtk, .vtu).

    returns : positions (n, 3) float in the file's units, tets (m, 4) int (unused vertices kept)
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == '.msh':
        with _gmsh(f'{path}: gmsh cannot read it') as gmsh:
            gmsh.open(str(path))
            positions, tets = _gmsh_tets()
        if len(positions) == 0:
            raise TetMeshError(f'{path}: no nodes in the file')
    elif suffix in ('.vtk', '.vtu'):
        import meshio
        try:
            mesh = meshio.read(path)
        except Exception as exc:  # meshio raises many types for broken files
            raise TetMeshError(f'{path}: meshio cannot read it ({exc})') from exc
        positions = np.asarray(mesh.points, dtype=np.float64)[:, :3]
        blocks = [c.data for c in mesh.cells if c.type == 'tetra']
        tets = np.concatenate(blocks).astype(np.int64) if blocks else np.zeros((0, 4), np.int64)
    else:
        raise TetMeshError(f'{path}: not a tetrahedral mesh format ({", ".join(TET_SUFFIXES)})')
    check(positions, tets, str(path))
    return positions, tets


def tetrahedralize(vertices: np.ndarray, faces: np.ndarray, edge_length: float,
                   name: str) -> tuple[np.ndarray, np.ndarray]:
    """Fill a closed, outward-wound triangle surface with tets of about ``edge_length``.

    gmsh re-meshes the surface to the target edge length and fills it with its Delaunay mesher
    (one thread: deterministic).

    vertices : (v, 3) float, m; faces : (f, 3) int; edge_length : m
    returns : positions (n, 3) float, m; tets (m, 4) int, positively oriented
    """
    with _gmsh(f'{name}: gmsh could not tetrahedralise the surface') as gmsh:
        gmsh.option.setNumber('General.NumThreads', 1)
        gmsh.model.add(name)
        surface = gmsh.model.addDiscreteEntity(2)
        gmsh.model.mesh.addNodes(2, surface, np.arange(1, len(vertices) + 1),
                                 np.asarray(vertices, dtype=np.float64).ravel())
        gmsh.model.mesh.addElementsByType(surface, 2, [], (np.asarray(faces) + 1).ravel())
        gmsh.model.mesh.classifySurfaces(math.pi, True, True, math.pi)
        gmsh.model.mesh.createGeometry()
        loop = gmsh.model.geo.addSurfaceLoop([e[1] for e in gmsh.model.getEntities(2)])
        gmsh.model.geo.addVolume([loop])
        gmsh.model.geo.synchronize()
        gmsh.option.setNumber('Mesh.MeshSizeMin', edge_length)
        gmsh.option.setNumber('Mesh.MeshSizeMax', edge_length)
        gmsh.option.setNumber('Mesh.MeshSizeFromCurvature', 0)
        gmsh.option.setNumber('Mesh.Algorithm3D', 1)
        gmsh.option.setNumber('Mesh.Optimize', 1)
        gmsh.model.mesh.generate(3)
        positions, tets = _gmsh_tets()
    if len(tets) == 0:
        raise TetMeshError(f'{name}: gmsh produced no tetrahedra from the surface')
    positions, tets = compact(positions, tets)
    tets = orient(positions, tets)
    check(positions, tets, name)
    return positions, tets
