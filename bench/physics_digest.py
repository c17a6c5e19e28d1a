"""Physics digest: a hash of what the engine computes along fixed trajectories, to show that a
change of the code left the physics bit for bit as it was (compare two runs' output).

Runs: the default scene and a 1k-particle block (``creation.block_model``), each integrator, with
an 8 mm sphere, a capsule (r 4 mm, 20 mm) and a box mesh tool (10 x 6 x 4 mm; the explicit scheme
with the sphere only): 50 steps with the tool away, then 400 steps of a press 4 mm deep (reached
after 150 steps, withdrawn over steps 300-360) while sliding 4 mm sideways. Each run's digest
hashes every step's force, torque and contact count, the contact model's force near the tool
every 50 steps, and the final positions and velocities.
Prints one JSON object: {"runs": {"model/integrator/tool": {"digest", "peak_force_n",
"max_contacts"}}}.
Run: .venv/bin/python bench/physics_digest.py > before.json (then after a change, and diff)
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import trimesh

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from soft_tissue_sim.building.builder import model_for_scene  # noqa: E402
from soft_tissue_sim.building.creation import block_model  # noqa: E402
from soft_tissue_sim.building.model import Material  # noqa: E402
from soft_tissue_sim.geometry.tools import CapsuleTool, MeshTool, Pose, SphereTool  # noqa: E402
from soft_tissue_sim.physics.engine import Engine, EngineConfigError  # noqa: E402
from soft_tissue_sim.physics.integrators import INTEGRATORS  # noqa: E402

LIVER = Material(youngs_modulus=5000.0, density=1060.0, damping_ratio=0.2, bending_ratio=0.05)
#: each tool and the distance from its reference point to its lowest point along -up, m
BOX = trimesh.creation.box((0.01, 0.006, 0.004))
TOOLS = {'sphere': (SphereTool(0.008), 0.008), 'capsule': (CapsuleTool(0.004, 0.02), 0.004),
         'mesh': (MeshTool(BOX.vertices, BOX.faces), 0.003)}


def run(model, integrator: str, tool, reach: float) -> dict:
    try:
        engine = Engine(model, tool, integrator)
    except EngineConfigError as exc:   # the explicit scheme beyond its step limit
        return {'refused': str(exc)}
    g = np.linalg.norm(model.gravity)
    up = -model.gravity / g if g else np.array([0.0, 1.0, 0.0])
    side = np.cross(up, [1.0, 0.0, 0.0])
    side /= np.linalg.norm(side)
    for _ in range(50):
        engine.step(Pose(model.rest_positions.max(axis=0) + 0.1))
    surface = np.unique(model.surface_triangles)
    surface = surface[~model.fixed[surface]]
    top = engine.positions[surface[np.argmax(engine.positions[surface] @ up)]].copy()
    digest, peak, contacts = hashlib.sha256(), 0.0, 0
    for k in range(400):
        press = min(1.0, k / 150) * 0.004 * (1.0 if k < 300 else max(0.0, 1 - (k - 300) / 60))
        centre = top + up * (reach - press) + side * 0.004 * np.sin(2 * np.pi * k / 300)
        step = engine.step(Pose(centre))
        for value in (step.force, step.torque, np.int64(len(step.contacts))):
            digest.update(np.asarray(value).tobytes())
        if k % 50 == 0:
            digest.update(np.asarray(engine.contact_model().force_at(centre + up * 5e-4)).tobytes())
        peak, contacts = max(peak, float(np.linalg.norm(step.force))), max(contacts,
                                                                           len(step.contacts))
    digest.update(engine.positions.tobytes())
    digest.update(engine.velocities.tobytes())
    return {'digest': digest.hexdigest()[:16], 'peak_force_n': round(peak, 4),
            'max_contacts': contacts}


def main() -> None:
    models = {'default': model_for_scene(REPO / 'config/scenes/default.yaml'),
              'block_1k': block_model(np.array([0.1, 0.1, 0.08]), 0.0096, LIVER,
                                      fixed_below=-0.0399)}
    runs = {}
    for name, model in models.items():
        for integrator in INTEGRATORS:
            for tool_name, (tool, reach) in TOOLS.items():
                if integrator == 'explicit' and tool_name != 'sphere':
                    continue
                runs[f'{name}/{integrator}/{tool_name}'] = run(model, integrator, tool, reach)
    print(json.dumps({'runs': runs}, indent=1, sort_keys=True))


if __name__ == '__main__':
    main()
