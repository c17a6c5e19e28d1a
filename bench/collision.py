"""Collision benchmark: per-step cost of the tool contact query and of tissue-tissue collision.

Prints one JSON object:
- ``tool_contact``: ToolContact.update on a 4200-particle block (about 2000 surface particles)
  for each tool shape, with the tool in free space (moving 0.5 mm a step above the tissue) and
  stroking through the surface at 0.5 m/s (contact particles set to their targets each step, as
  the engine does): ``free_us`` and ``contact_us`` (p50, p99, mean, max), ``contacts`` (mean,
  max).
- ``tissue_collision``: TissueCollision.resolve on two touching blocks and on the default scene
  (liver, gallbladder, kidney): at rest, and while a dent pushes one organ into the other at
  5 mm/s (incremental displacement each 1 ms step, resolve every step, and every 4th step):
  ``us`` (p50, p99, mean, max) of the calls that needed no list rebuild, ``rebuild_call_us`` of
  those that rebuilt a pair's lists first, ``calls_with_rebuild``, ``init_ms``, ``moved_mean``
  (particles pushed out per call).
Timings are wall-clock on a shared 2-core machine: expect noise, read p50 rather than max.
Run: .venv/bin/python bench/collision.py
"""
from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from soft_tissue_sim.building.assembly import OrganPart, assemble_model  # noqa: E402
from soft_tissue_sim.building.creation import block_model, box_tetmesh  # noqa: E402
from soft_tissue_sim.building.model import InterfaceInfo, Material, TissueModel  # noqa: E402
from soft_tissue_sim.geometry.collision import TissueCollision, ToolContact  # noqa: E402
from soft_tissue_sim.geometry.tools import CapsuleTool, MeshTool, Pose, SphereTool  # noqa: E402

MATERIAL = Material(youngs_modulus=5000.0, density=1000.0, damping_ratio=0.1, bending_ratio=0.0)
DT = 1e-3
SPEED = 0.5


def stats(seconds: list[float]) -> dict:
    us = np.asarray(seconds) * 1e6
    return {'p50': round(float(np.median(us)), 1), 'p99': round(float(np.percentile(us, 99)), 1),
            'mean': round(float(us.mean()), 1), 'max': round(float(us.max()), 1)}


def tool_contact(steps: int) -> dict:
    model = block_model([0.14, 0.14, 0.02], 0.005, MATERIAL)
    top = float(model.rest_positions[:, 2].max())
    icosphere = trimesh.creation.icosphere(subdivisions=3, radius=0.002)
    tilt = [math.sin(math.radians(15)), 0.0, 0.0, math.cos(math.radians(15))]  # 30 degrees
    tools = {
        'sphere_r1mm': (SphereTool(0.001), None),
        'sphere_r5mm': (SphereTool(0.005), None),
        'capsule_r2mm_l30mm': (CapsuleTool(0.002, 0.03), tilt),
        'mesh_icosphere_r2mm_1280_faces': (MeshTool(icosphere.vertices, icosphere.faces), None),
    }
    result = {'particles': model.n_particles}
    for name, (tool, orientation) in tools.items():
        contact = ToolContact(model, tool)
        result['surface_particles'] = len(contact.candidates)
        orientation = orientation or [0.0, 0.0, 0.0, 1.0]
        n = steps if not isinstance(tool, MeshTool) else steps // 10
        out = {}
        # free: 1 cm above the surface; contact: 1.5 mm deep, along a row of surface particles
        for case, depth in (('free', -0.01), ('contact', 0.0015)):
            rest = model.rest_positions
            start = np.array([-0.05, 0.0, top - depth + getattr(tool, 'radius', 0.002)])
            travel = SPEED * DT * np.arange(n + 1)  # back and forth over 10 cm
            stroke = 0.1 - np.abs(travel % 0.2 - 0.1)
            poses = [Pose(start + [s, 0.0, 0.0], orientation) for s in stroke]
            for before, after in zip(poses[:20], poses[1:21]):  # warm-up (JIT, caches)
                contact.update(rest, before, after)
            times, counts = [], []
            x = rest.copy()
            for before, after in zip(poses, poses[1:]):
                t0 = time.perf_counter()
                index, target, _ = contact.update(x, before, after)
                times.append(time.perf_counter() - t0)
                x = rest.copy()  # a stiff tissue: what the tool lets go of springs back
                x[index] = target
                counts.append(len(index))
            out[f'{case}_us'] = stats(times)
            if case == 'contact':
                out['contacts'] = {'mean': round(float(np.mean(counts)), 1),
                                   'max': int(np.max(counts))}
        result[name] = out
    return result


def two_blocks() -> TissueModel:
    """Two stacked blocks 0.5 mm apart, joined by contact-only interface springs."""
    top_x, top_t = box_tetmesh([0.08, 0.08, 0.02], 0.005, center=[0.0, 0.0, 0.01025])
    low_x, low_t = box_tetmesh([0.1, 0.1, 0.02], 0.005, center=[0.0013, 0.0021, -0.01025])
    parts = [OrganPart('upper', top_x, top_t, MATERIAL), OrganPart('lower', low_x, low_t, MATERIAL)]
    interface = InterfaceInfo(('upper', 'lower'), 0.002, 200.0, 0.1, 0.0, False)
    return assemble_model(parts, [interface], [], frame_id='scene',
                          gravity=np.array([0.0, 0.0, -9.8]))


def dent_field(model, organ: int, other: int, sigma: float) -> np.ndarray:
    """Unit-depth Gaussian displacement (n, 3) centred on the point of ``organ``'s surface
    nearest ``other``, pointing into ``other``."""
    x = model.rest_positions
    mine = np.unique(model.surface_triangles[model.organ_slice('triangle', organ)])
    theirs = np.unique(model.surface_triangles[model.organ_slice('triangle', other)])
    distance = np.linalg.norm(x[mine][:, None] - x[theirs][None], axis=2)
    i, j = np.unravel_index(np.argmin(distance), distance.shape)
    centre = x[mine[i]]
    direction = x[theirs].mean(axis=0) - x[mine].mean(axis=0)
    direction /= np.linalg.norm(direction)
    weight = np.exp(-np.sum((x - centre) ** 2, axis=1) / (2 * sigma ** 2))
    weight[model.particle_organ != organ] = 0.0
    weight[model.fixed] = 0.0
    return weight[:, None] * direction


def tissue_collision(model, organ: int, other: int, sigma: float, steps: int) -> dict:
    TissueCollision(model)  # loads the kernels
    t0 = time.perf_counter()
    collision = TissueCollision(model)
    init_ms = (time.perf_counter() - t0) * 1e3
    x, v = model.rest_positions.copy(), np.zeros_like(model.rest_positions)
    collision.resolve(x, v)  # warm-up (loads the kernel)
    rest = []
    for _ in range(steps):
        t0 = time.perf_counter()
        collision.resolve(x, v)
        rest.append(time.perf_counter() - t0)
    result = {'particles': model.n_particles, 'organs': [o.name for o in model.organs],
              'lists': collision.candidates, 'init_ms': round(init_ms, 2),
              'rest_us': stats(rest)}
    field = dent_field(model, organ, other, sigma) * (0.005 * DT)  # 5 mm/s
    for every in (1, 4):
        collision = TissueCollision(model)
        x, v = model.rest_positions.copy(), np.zeros_like(model.rest_positions)
        collision.resolve(x, v)
        times, rebuilding, moved = [], [], []
        for step in range(steps):
            if step < 0.8 * steps:  # press, then hold
                x += field
            if step % every == 0:
                builds = collision.builds
                t0 = time.perf_counter()
                moved.append(collision.resolve(x, v))
                (rebuilding if collision.builds > builds else times).append(
                    time.perf_counter() - t0)
        result[f'press_every_{every}_steps'] = {
            'us': stats(times), 'calls_with_rebuild': len(rebuilding),
            'rebuild_call_us': stats(rebuilding) if rebuilding else None,
            'moved_mean': round(float(np.mean(moved)), 1),
            'dent_mm': round(0.8 * steps * 0.005 * DT * 1e3, 2)}
    return result


def default_scene():
    from soft_tissue_sim.building.builder import model_for_scene
    return model_for_scene(REPO / 'config' / 'scenes' / 'default.yaml')


def main() -> None:
    steps = 2000
    out = {'tool_contact': tool_contact(steps)}
    blocks = two_blocks()
    tissue = {'two_blocks': tissue_collision(blocks, 1, 0, 0.015, steps)}
    model = default_scene()
    names = [o.name for o in model.organs]
    tissue['default_scene'] = tissue_collision(model, names.index('gallbladder'),
                                               names.index('liver'), 0.015, steps)
    out['tissue_collision'] = tissue
    out['note'] = 'wall-clock on a shared 2-core machine, numba kernels warm'
    print(json.dumps(out))


if __name__ == '__main__':
    main()
