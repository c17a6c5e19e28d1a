"""Anchors: which particles hard tissue holds fixed (a plane, a box, a hard-tissue surface)."""
from __future__ import annotations

import numpy as np
import trimesh

from .scene import AnchorSpec


def select(anchor: AnchorSpec, positions: np.ndarray,
           hard: dict[str, trimesh.Trimesh]) -> np.ndarray:
    """Particles held by one anchor.

    positions : (n, 3) float, m, scene frame
    hard : hard-tissue surfaces by name, m, scene frame
    returns : (n,) bool
    """
    if anchor.kind == 'plane':
        normal = np.asarray(anchor.normal) / np.linalg.norm(anchor.normal)
        return np.abs((positions - np.asarray(anchor.point)) @ normal) <= anchor.distance
    if anchor.kind == 'box':
        return np.all((positions >= anchor.box_min) & (positions <= anchor.box_max), axis=1)
    surface = hard[anchor.hard_tissue]
    _, distance, _ = trimesh.proximity.closest_point(surface, positions)
    inside = surface.contains(positions)
    return (distance <= anchor.distance) | inside
