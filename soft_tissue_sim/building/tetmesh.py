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
import trimesh

from soft_tissue_sim.errors import InputError, file_problem

from .springs import tet_volumes

TET_SUFFIXES = ('.msh', '.vtk', '.vtu')

#: The gmsh API keeps global state; one caller at a time.
_GMSH_LOCK = threading.Lock()

_TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])

#: Most tetrahedra :func:`tetrahedralize` may make of one organ, as estimated before meshing by
#: :func:`expected_tets`: a finer organ could not be simulated within the 1 ms step, and the
#: limit keeps a mistaken resolution or voxel size from running gmsh unbounded
#: (docs/model-building.md).
MAX_ORGAN_TETS = 200_000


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
    """Raise :class:`TetMeshError` naming ``name`` unless the mesh is one solid.

    Refused: no tets, non-finite coordinates, indices out of range, zero-volume tets, tets that
    repeat another (the same four vertices: counted twice in the mass, and their faces make the
    boundary non-manifold), and tets that form more than one part through shared faces. Parts
    that touch only along an edge or at a vertex count as separate: one spring or particle would
    hinge them, and their boundary is not a closed manifold surface.

    positions : (n, 3) float; tets : (m, 4) int
    """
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
    _, first, inverse = np.unique(np.sort(tets, axis=1), axis=0, return_index=True,
                                  return_inverse=True)
    if len(first) < len(tets):
        again = int(np.flatnonzero(first[inverse.ravel()] != np.arange(len(tets)))[0])
        raise TetMeshError(f'{name}: {len(tets) - len(first)} tetrahedra repeat another one (the '
                           f'same 4 vertices: tets {first[inverse.ravel()[again]]} and {again}); '
                           'remove the duplicates')
    parts = _face_parts(tets)
    if parts.max() > 0:
        sizes = sorted(np.bincount(parts).tolist(), reverse=True)
        shown = ', '.join(map(str, sizes[:4])) + (', ...' if len(sizes) > 4 else '')
        raise TetMeshError(f'{name}: the tetrahedra form {len(sizes)} separate parts ({shown} '
                           'tets) joined by no shared face; give each organ its own file')


def _face_parts(tets: np.ndarray) -> np.ndarray:
    """Label of each tet's part, the parts being connected through shared faces.

    tets : (m, 4) int
    returns : (m,) int, 0 to (parts - 1)
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    faces = np.sort(tets[:, _TET_FACES].reshape(-1, 3), axis=1)
    _, face = np.unique(faces, axis=0, return_inverse=True)
    # the graph of tets and their faces: tet t is node t, face f is node m + f
    m, nodes = len(tets), len(tets) + int(face.max()) + 1
    graph = coo_matrix((np.ones(4 * m), (np.repeat(np.arange(m), 4), m + face.ravel())),
                       shape=(nodes, nodes))
    return connected_components(graph, directed=False)[1][:m]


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
    problem = file_problem(path)
    if problem:
        raise TetMeshError(f'{path}: {problem}')
    if suffix == '.msh':
        with _gmsh(f'{path}: gmsh cannot read it') as gmsh:
            gmsh.open(str(path))
            positions, tets = _gmsh_tets()
        if len(positions) == 0:
            raise TetMeshError(f'{path}: no nodes in the file')
    elif suffix in ('.vtk', '.vtu'):
        import meshio

        # The format's own reader: meshio.read prints its readers' errors to stdout and ends the
        # process (sys.exit) on a file none of them takes.
        reader = meshio.vtk.read if suffix == '.vtk' else meshio.vtu.read
        try:
            mesh = reader(str(path))
        except Exception as exc:  # meshio raises many types for broken files
            detail = f' ({exc})' if str(exc) else ''  # a truncated VTK file gives no message
            raise TetMeshError(f'{path}: meshio cannot read it{detail}') from exc
        positions = np.asarray(mesh.points, dtype=np.float64)[:, :3]
        blocks = [c.data for c in mesh.cells if c.type == 'tetra']
        tets = np.concatenate(blocks).astype(np.int64) if blocks else np.zeros((0, 4), np.int64)
    else:
        raise TetMeshError(f'{path}: not a tetrahedral mesh format ({", ".join(TET_SUFFIXES)})')
    check(positions, tets, str(path))
    return positions, tets


def expected_tets(volume: float, edge_length: float) -> float:
    """Tets needed to fill ``volume``: over the volume of a regular tet of ``edge_length``,
    edge^3 / (6 sqrt 2).

    volume : m^3; edge_length : m
    """
    return volume * 6.0 * math.sqrt(2.0) / edge_length ** 3


def tetrahedralize(vertices: np.ndarray, faces: np.ndarray, edge_length: float,
                   name: str) -> tuple[np.ndarray, np.ndarray]:
    """Fill a closed, outward-wound triangle surface with tets of about ``edge_length``.

    gmsh re-meshes the surface to the target edge length and fills it with its Delaunay mesher
    (one thread: deterministic). Refused before meshing if :func:`expected_tets` of the enclosed
    volume exceeds :data:`MAX_ORGAN_TETS`.

    vertices : (v, 3) float, m; faces : (f, 3) int; edge_length : m
    returns : positions (n, 3) float, m; tets (m, 4) int, positively oriented
    """
    volume = abs(trimesh.Trimesh(vertices, faces, process=False).volume)
    estimate = expected_tets(volume, edge_length)
    if estimate > MAX_ORGAN_TETS:
        finest = edge_length * (estimate / MAX_ORGAN_TETS) ** (1.0 / 3.0)  # m
        raise TetMeshError(
            f'{name}: about {estimate:,.0f} tetrahedra expected at a resolution of '
            f'{edge_length * 1e3:g} mm ({volume * 1e6:.1f} mL over the volume of a regular '
            f'tetrahedron of that edge), more than the {MAX_ORGAN_TETS:,} tetrahedra an organ '
            f'may have on this machine; set its resolution to '
            f'{math.ceil(finest * 1e4) / 10:.1f} mm or more')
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
    return positions, orient(positions, tets)     # checked, like every part, by assemble_model
