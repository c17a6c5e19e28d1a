"""Islands of a tissue model, the parts that no spring joins to the rest, each simulated on its
own, and the tests of rest and sleep that let the engine skip an island (velocities (n, 3) m/s,
forces (n, 3) N).
"""
from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from soft_tissue_sim.building.model import TissueModel
from soft_tissue_sim.jit import JIT

from .forces import ForceField, SpringNetwork
from .integrators import ImplicitEuler, SymplecticEuler

#: m/s and s: defaults of the sleeping of the tissue (:class:`~.engine.Engine`)
SLEEP_SPEED = 1e-4
SLEEP_TIME = 0.5


@numba.njit(**JIT)
def slower_than(v, speed):
    """Whether every particle moves slower than ``speed`` (v (n, 3) m/s; speed m/s)."""
    limit = speed * speed
    for i in range(v.shape[0]):
        if not v[i, 0] * v[i, 0] + v[i, 1] * v[i, 1] + v[i, 2] * v[i, 2] < limit:
            return False
    return True


@numba.njit(**JIT)
def at_rest(v, f_int, weight, held):
    """Whether every velocity is zero and the total force f_int + weight on every particle not
    held is zero: then an integrator step (and the push-out, which finds nothing new) leaves
    the state as it is."""
    for i in range(v.shape[0]):
        for a in range(3):
            if v[i, a] != 0.0 or (f_int[i, a] + weight[i, a] != 0.0 and not held[i]):
                return False
    return True


@numba.njit(**JIT)
def mark_islands(island_of, particles, flags):
    """flags[island_of[p]] = True for every particle p of ``particles``."""
    for q in range(len(particles)):
        flags[island_of[particles[q]]] = True


def island_ranges(model: TissueModel) -> list[tuple[tuple[int, ...], slice]]:
    """The organs that springs join (interface springs, and structural springs of a model that
    has any between two organs), directly or through others, in the smallest groups whose
    particles are contiguous ranges (organs lie in the particle array one after the other;
    groups whose ranges interleave are merged): (organ indices, particle range) in particle
    order. No spring joins two groups."""
    organs = len(model.organs)
    pairs = np.concatenate([model.springs, model.interface_pairs]).astype(np.int64)
    ends = model.particle_organ[pairs.reshape(-1, 2)]
    cross = ends[ends[:, 0] != ends[:, 1]]
    graph = coo_matrix((np.ones(len(cross)), (cross[:, 0], cross[:, 1])), (organs, organs))
    _, label = connected_components(graph, directed=False)
    offsets = model.particle_offsets
    groups: list[list] = []   # [lo, hi, organs]; a component's organs span first to last
    components = (np.flatnonzero(label == c) for c in range(label.max() + 1))
    for members in sorted(components, key=lambda m: m[0]):
        lo, hi = int(offsets[members[0]]), int(offsets[members[-1] + 1])
        if groups and lo < groups[-1][1]:
            groups[-1][1] = max(groups[-1][1], hi)
            groups[-1][2] += members.tolist()
        else:
            groups.append([lo, hi, members.tolist()])
    return [(tuple(sorted(members)), slice(lo, hi)) for lo, hi, members in groups]


@dataclass(eq=False)
class Island:
    """A part of the model that no spring joins to the rest (:func:`island_ranges`), simulated
    on its own: its springs, force field and integrator over its particle range (particle
    ``particles.start`` numbered 0). The engine skips an island at rest or asleep."""

    organs: tuple[int, ...]
    particles: slice
    network: SpringNetwork
    field: ForceField
    integrator: ImplicitEuler | SymplecticEuler
