"""Procedural tetrahedral meshes and models: test bodies and benchmark sizes."""
from __future__ import annotations

import numpy as np

from .assembly import OrganPart, assemble_model
from .model import Material, TissueModel

# Kuhn (Freudenthal) split of the unit cube into 6 tets along the main diagonal 0 -> 7; corner c
# of the cube is at (c & 1, (c >> 1) & 1, (c >> 2) & 1). Neighbouring cubes share face diagonals.
_KUHN = np.array([[0, 1, 3, 7], [0, 1, 5, 7], [0, 2, 3, 7],
                  [0, 2, 6, 7], [0, 4, 5, 7], [0, 4, 6, 7]])


def box_tetmesh(extents: np.ndarray, edge_length: float,
                center: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """A box filled with a regular grid of cubes, each split into 6 Kuhn tets.

    extents : (3,) float, m, box size; edge_length : m, cube edge (rounded so cubes fit exactly)
    center : (3,) float, m, box centre (default: origin)
    returns : positions (n, 3) float, m; tets (m, 4) int, positively oriented
    """
    extents = np.asarray(extents, dtype=np.float64)
    cells = np.maximum(1, np.round(extents / edge_length).astype(int))
    axes = [np.linspace(-e / 2, e / 2, c + 1) for e, c in zip(extents, cells)]
    grid = np.stack(np.meshgrid(*axes, indexing='ij'), axis=-1).reshape(-1, 3)
    if center is not None:
        grid = grid + np.asarray(center, dtype=np.float64)
    nx, ny, nz = cells + 1
    ii, jj, kk = np.meshgrid(*[np.arange(c) for c in cells], indexing='ij')
    base = (ii * ny * nz + jj * nz + kk).ravel()
    corner = np.array([(c & 1) * ny * nz + ((c >> 1) & 1) * nz + ((c >> 2) & 1) for c in range(8)])
    tets = (base[:, None, None] + corner[_KUHN][None]).reshape(-1, 4)
    from .tetmesh import orient
    return grid, orient(grid, tets)


def block_model(extents: np.ndarray, edge_length: float, material: Material,
                fixed_below: float | None = None, gravity: np.ndarray = (0.0, 0.0, -9.8),
                frame_id: str = 'scene', name: str = 'block') -> TissueModel:
    """A one-organ model of a box centred at the origin (tests, benchmarks).

    extents : (3,) float, m; edge_length : m
    fixed_below : m; particles with z at or below this height are fixed (None: nothing fixed)
    """
    positions, tets = box_tetmesh(extents, edge_length)
    fixed = None if fixed_below is None else positions[:, 2] <= fixed_below + 1e-12
    part = OrganPart(name=name, positions=positions, tets=tets, material=material, fixed=fixed)
    return assemble_model([part], [], [], frame_id=frame_id, gravity=np.asarray(gravity))
