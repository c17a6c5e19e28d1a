"""Where the demo's virtual device presses: a target on the exposed face of an organ of the
model, mapped into the device frame through the bridge's parameters (positions in m).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import yaml

from haptic_bridge.mapping import DeviceMapping
from soft_tissue_sim.building.model import TissueModel
from soft_tissue_sim.errors import InputError, yaml_problem

#: m of free path the probe needs before the surface it presses (its rest and approach)
PROBE_REACH_M = 0.05


def node_parameters(files: list[Path]) -> dict[str, dict]:
    """node name -> parameters, from the ``name: {ros__parameters: {...}}`` sections of ROS
    parameter files, later files overriding earlier ones (as ``--params-file`` does)."""
    merged: dict[str, dict] = {}
    for path in files:
        try:
            data = yaml.safe_load(Path(path).read_text()) or {}
        except OSError as exc:
            raise InputError(f'{path}: cannot read the ROS parameter file '
                             f'({exc.strerror or exc})') from exc
        except yaml.YAMLError as exc:
            raise InputError(f'{path}: not a valid ROS parameter file '
                             f'({yaml_problem(exc)})') from exc
        if not isinstance(data, dict):
            raise InputError(f'{path}: a ROS parameter file maps node names to sections')
        for node, section in data.items():
            if isinstance(section, dict) and isinstance(section.get('ros__parameters'), dict):
                merged.setdefault(str(node).lstrip('/'), {}).update(section['ros__parameters'])
    return merged


def probe_settings(model: TissueModel, params: dict[str, dict]) -> dict | None:
    """Where the virtual device presses: the ``demo`` section's ``probe_organ`` (empty or absent:
    keep the virtual device's own ``target``), through the bridge's mapping.

    Returns {'organ', 'target_scene', 'target_device'} (m) or None.
    """
    organ = params.get('demo', {}).get('probe_organ', '')
    if not organ:
        return None
    try:
        bridge, device = params['haptic_bridge'], params['virtual_device']
        mapping = DeviceMapping.from_parameters(bridge)
        direction = np.asarray(device['press_direction'], dtype=float)
        radius = float(params['simulator']['tool_radius'])
    except KeyError as exc:
        raise InputError(f'the parameter files set no {exc.args[0]} (needed to place the probe '
                         f'on {organ!r})') from None
    scene_direction = mapping.matrix @ direction
    target = probe_target(model, organ, scene_direction, radius)
    low, high = np.asarray(bridge.get('workspace_min', [-math.inf] * 3)), \
        np.asarray(bridge.get('workspace_max', [math.inf] * 3))
    if np.any(target < low) or np.any(target > high):
        raise InputError(f'the probe target {target.round(4).tolist()} on {organ!r} is outside '
                         f'the bridge workspace {low.tolist()} .. {high.tolist()}')
    device_target, _ = mapping.unmap_pose(target, np.array((0.0, 0.0, 0.0, 1.0)))
    return {'organ': organ, 'target_scene': [round(float(v), 5) for v in target],
            'target_device': [round(float(v), 5) for v in device_target]}


def probe_target(model: TissueModel, organ: str, direction: np.ndarray,
                 radius: float, reach: float = PROBE_REACH_M) -> np.ndarray:
    """Scene point (3,) m for the centre of a sphere tool of ``radius`` that touches ``organ``
    at rest, coming along ``direction`` (3,) (the press direction, scene frame).

    The touched particle is one of the organ's free surface particles with no tissue (any organ,
    hard tissue, the organ itself) within 2 radius of the tool's straight path over ``reach`` m
    before it: among those, the one nearest the middle of that exposed face.
    """
    try:
        index = model.organ_index(organ)
    except KeyError as exc:
        raise InputError(f'probe_organ: {exc.args[0]}') from None
    up = -np.asarray(direction, dtype=float)
    up /= np.linalg.norm(up)
    x = model.rest_positions
    obstacles = np.vstack([x, model.hard_vertices])
    height = obstacles @ up                                     # (k,) along the approach
    across = obstacles - np.outer(height, up)                   # (k, 3) in the plane across it
    surface = np.unique(model.surface_triangles)
    own = surface[(model.particle_organ[surface] == index) & ~model.fixed[surface]]
    clear = []
    for i in own:
        ahead = (height > height[i] + 1e-9) & (height < height[i] + reach)
        near = np.einsum('ij,ij->i', across[ahead] - across[i], across[ahead] - across[i])
        if not np.any(near < (2.0 * radius) ** 2):
            clear.append(i)
    if not clear:
        raise InputError(f'probe_organ: no surface of {organ!r} can be reached along '
                         f'{(-up).round(3).tolist()} without touching other tissue first')
    middle = across[clear].mean(axis=0)
    best = clear[int(np.argmin(np.linalg.norm(across[clear] - middle, axis=1)))]
    return x[best] + radius * up
