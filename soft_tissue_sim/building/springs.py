"""Spring constants of the mass-spring model from a tetrahedral mesh.

Lloyd, Szekely and Harders (2007) give the stiffness of a tet-edge spring network that best matches
linear elasticity; such a network can only represent Poisson's ratio 1/4.
"""
from __future__ import annotations

import numpy as np

from soft_tissue_sim import portable

#: Lloyd 2007 tetrahedral stiffness factor: k = LLOYD_FACTOR * E * l_t per tet sharing the edge.
LLOYD_FACTOR = 2.0 * np.sqrt(2.0) / 25.0

#: Poisson's ratio that a Lloyd spring network represents.
POISSON_RATIO = 0.25

_TET_EDGES = np.array([[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]])


def tet_volumes(positions: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """Signed volumes of tetrahedra.

    positions : (n, 3) float, m
    tets : (m, 4) int
    returns : (m,) float, m^3, positive for right-handed (outward-oriented) tets
    """
    p = positions[tets]
    return np.einsum('ij,ij->i', p[:, 1] - p[:, 0],
                     np.cross(p[:, 2] - p[:, 0], p[:, 3] - p[:, 0])) / 6.0


def tet_edges(tets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unique edges of a tet mesh and, for each of the 6 m tet-edges, its index among them.

    tets : (m, 4) int
    returns : edges (s, 2) int sorted (i < j, rows lexicographic); inverse (m, 6) int
    """
    pairs = np.sort(tets[:, _TET_EDGES].reshape(-1, 2), axis=1)
    edges, inverse = np.unique(pairs, axis=0, return_inverse=True)
    return edges, inverse.reshape(-1, 6)


def equivalent_edge_length(volumes: np.ndarray) -> np.ndarray:
    """Edge of the regular tetrahedron of each volume, l_t = (6 sqrt(2) V_t)^(1/3).

    volumes : (m,) float, m^3 (positive)
    returns : (m,) float, m
    """
    return portable.cbrt(6.0 * np.sqrt(2.0) * volumes)


def lloyd_stiffness(volumes: np.ndarray, inverse: np.ndarray, n_edges: int,
                    youngs_modulus: float | np.ndarray) -> np.ndarray:
    """Structural spring stiffness k_ij = sum over tets t of edge (i, j) of (2 sqrt 2 / 25) E l_t.

    volumes : (m,) float, m^3, rest volumes
    inverse : (m, 6) int, edge index of each tet edge (from :func:`tet_edges`)
    youngs_modulus : Pa, scalar or (m,) per tet
    returns : (n_edges,) float, N/m
    """
    per_tet = LLOYD_FACTOR * np.broadcast_to(youngs_modulus, volumes.shape) \
        * equivalent_edge_length(volumes)
    return np.bincount(inverse.ravel(), weights=np.repeat(per_tet, 6), minlength=n_edges)


def lumped_masses(volumes: np.ndarray, tets: np.ndarray, n_particles: int,
                  density: float | np.ndarray) -> np.ndarray:
    """Lumped particle masses m_i = sum over tets t of i of rho V_t / 4.

    volumes : (m,) float, m^3; tets : (m, 4) int; density : kg/m^3, scalar or (m,)
    returns : (n_particles,) float, kg
    """
    quarter = np.broadcast_to(density, volumes.shape) * volumes / 4.0
    return np.bincount(tets.ravel(), weights=np.repeat(quarter, 4), minlength=n_particles)


def damping_constants(stiffness: np.ndarray, masses: np.ndarray, pairs: np.ndarray,
                      damping_ratio: float | np.ndarray) -> np.ndarray:
    """Spring damping c_ij = zeta 2 sqrt(k_ij mu_ij), mu_ij = m_i m_j / (m_i + m_j).

    stiffness : (s,) N/m; masses : (n,) kg; pairs : (s, 2) int; damping_ratio : scalar or (s,)
    returns : (s,) float, N s/m
    """
    mi, mj = masses[pairs[:, 0]], masses[pairs[:, 1]]
    reduced = mi * mj / (mi + mj)
    return damping_ratio * 2.0 * np.sqrt(stiffness * reduced)


def bending_constants(stiffness: np.ndarray, rest_lengths: np.ndarray,
                      bending_ratio: float | np.ndarray) -> np.ndarray:
    """Flexural spring constants k^b_ij = beta k_ij l0 (N/rad).

    stiffness : (s,) N/m; rest_lengths : (s,) m; bending_ratio : scalar or (s,)
    """
    return bending_ratio * stiffness * rest_lengths
