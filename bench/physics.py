"""Physics benchmark: cost of one engine step per model and integrator, at dt = 1 ms.

Models: ``default`` (config/scenes/default.yaml, when the builder can build it) and liver-like
blocks of about 1k, 5k and 20k particles (``creation.block_model``, 100 x 100 x 80 mm, bottom
fixed, E = 5 kPa, rho = 1060 kg/m^3, zeta = 0.2, beta = 0.05 as the default scene's liver).
For each model and integrator: 300 steps with the tool far from the tissue (``us_per_step``,
median wall time of Engine.step, Python overhead and tissue-tissue collision included;
``steps_per_s`` = 1e6 / us_per_step), then 500 steps of an 8 mm sphere pressed 3 mm into the
uppermost surface (along -gravity, or anterior +y in a scene without gravity) while it slides
sideways (``contact_us_per_step``, median of the last 300; ``contact_steps_per_s`` =
1e6 / contact_us_per_step).
``kernel_us_per_step`` is the numba work alone (forces + integrator update on the same state,
best of 20 repeats); ``cg_iterations`` the mean linear-solver iterations; ``stable`` that the
run stayed finite and bounded (every particle within 0.5 m of its rest position); ``refused`` the
engine's message when it refuses the integrator at this dt (beyond the explicit step limit).
Prints one JSON object: {"dt_s", "threads", "results": [one object per model and integrator]}.
Timings are wall-clock on a shared 2-core machine, one thread: expect noise.
Run: .venv/bin/python bench/physics.py [--quick]
"""
from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from soft_tissue_sim.building.creation import block_model  # noqa: E402
from soft_tissue_sim.building.model import Material, TissueModel  # noqa: E402
from soft_tissue_sim.geometry.tools import Pose, SphereTool  # noqa: E402
from soft_tissue_sim.physics.engine import Engine, EngineConfigError  # noqa: E402
from soft_tissue_sim.physics.forces import gravity_forces  # noqa: E402
from soft_tissue_sim.physics.integrators import DEFAULT_INTEGRATOR, INTEGRATORS  # noqa: E402

LIVER = Material(youngs_modulus=5000.0, density=1060.0, damping_ratio=0.2, bending_ratio=0.05)
BLOCKS = {'block_1k': 0.0096, 'block_5k': 0.0059, 'block_20k': 0.0036}   # edge, m
RADIUS, DEPTH = 0.008, 0.003
#: the press direction of a scene without gravity (the default scene compensates it): anterior,
#: +y of the RAS scene frame, where a supine patient is touched from
ANTERIOR = np.array([0.0, 1.0, 0.0])


def models() -> dict[str, TissueModel]:
    found = {}
    scene = REPO / 'config' / 'scenes' / 'default.yaml'
    try:
        from soft_tissue_sim.building.builder import model_for_scene
        found['default'] = model_for_scene(scene)
    except (ImportError, OSError, ValueError) as exc:
        print(f'default scene skipped: {exc}', file=sys.stderr)
    for name, edge in BLOCKS.items():
        found[name] = block_model(np.array([0.1, 0.1, 0.08]), edge, LIVER, fixed_below=-0.0399)
    return found


def kernel_time(engine: Engine) -> float:
    """Best time of forces + integrator update of every island on a copy of the engine's
    state, s."""
    x, v = engine.positions.copy(), engine.velocities.copy()
    held = engine.model.fixed.copy()
    internal = np.zeros_like(x)
    weight = gravity_forces(engine.model)
    best = np.inf
    for _ in range(20):
        xs, vs = x.copy(), v.copy()
        start = time.perf_counter()
        for island in engine.islands:
            p = island.particles
            island.integrator.forces(island.field, xs[p], vs[p], internal[p])
            island.integrator.advance(island.field, xs[p], vs[p], internal[p], weight[p],
                                      held[p])
        best = min(best, time.perf_counter() - start)
    return best


def run(model: TissueModel, integrator: str, free_steps: int, contact_steps: int) -> dict:
    try:
        engine = Engine(model, SphereTool(RADIUS), integrator)
    except EngineConfigError as exc:   # the explicit scheme beyond its step limit
        return {'model': model.scene_name or 'block', 'particles': model.n_particles,
                'integrator': integrator, 'stable': False, 'refused': str(exc)}
    rest = model.rest_positions
    g = float(np.linalg.norm(model.gravity))
    up = -model.gravity / g if g > 0 else ANTERIOR
    far = Pose(rest.max(axis=0) + 0.1)
    stable, times, iterations = True, [], []

    def step(pose: Pose):
        nonlocal stable
        start = time.perf_counter()
        result = engine.step(pose)
        times.append(time.perf_counter() - start)
        iterations.append(result.iterations)
        if not (np.isfinite(engine.positions).all()
                and np.abs(engine.positions - rest).max() < 0.5):
            stable = False
        return result

    for _ in range(free_steps):
        step(far)
    free_us = float(np.median(times[100:])) * 1e6
    kernel_us = kernel_time(engine) * 1e6
    surface = np.unique(model.surface_triangles)
    surface = surface[~model.fixed[surface]]
    top = engine.positions[surface[np.argmax(engine.positions[surface] @ up)]].copy()
    side = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    times.clear()
    contacts = []
    for k in range(contact_steps):
        if not stable:
            break
        press = min(1.0, k / 200) * DEPTH
        centre = top + up * (RADIUS - press) + side * 0.003 * np.sin(2 * np.pi * k / 500)
        contacts.append(len(step(Pose(centre)).contacts))
    contact_us = float(np.median(times[200:])) * 1e6 if len(times) > 200 else None
    return {
        'model': model.scene_name or 'block', 'particles': model.n_particles,
        'springs': int(len(model.springs) + len(model.interface_pairs)),
        'integrator': integrator, 'default': integrator == DEFAULT_INTEGRATOR,
        'stable': stable, 'us_per_step': round(free_us, 1),
        'steps_per_s': round(1e6 / free_us, 1),
        'contact_us_per_step': None if contact_us is None else round(contact_us, 1),
        'contact_steps_per_s': None if contact_us is None else round(1e6 / contact_us, 1),
        'kernel_us_per_step': round(kernel_us, 1),
        'cg_iterations': round(float(np.mean(iterations)), 2),
        'contacts': round(float(np.mean(contacts[200:])), 1) if len(contacts) > 200 else None,
    }


def main() -> None:
    quick = '--quick' in sys.argv
    results = []
    for name, model in models().items():
        for integrator in INTEGRATORS:
            result = run(model, integrator, 200 if quick else 300, 300 if quick else 500)
            result['model'] = name
            results.append(result)
            print(json.dumps(result), file=sys.stderr)
    print(json.dumps({'dt_s': 1e-3, 'threads': 1, 'cpu_count': os.cpu_count(),
                      'results': results}))


if __name__ == '__main__':
    main()
