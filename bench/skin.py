"""The skin against the tets: per organ of the default scene and of a block on a 5 mm mesh.

For each organ prints its skin's vertex and triangle counts, whether it is closed and wound
outward, the mean skin edge, the largest and mean distance of the skin's vertices from the tet
mesh's boundary (model.surface_triangles), in all, outside and inside it, the share of them
outside it and the smallest barycentric weight. One JSON object: {"model/organ": {...}}.
Run: .venv/bin/python bench/skin.py [SCENE.yaml]
"""
from __future__ import annotations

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


def figures(model) -> dict:
    out = {}
    for i, organ in enumerate(model.organs):
        vertices = model.organ_slice('skin_vertex', i)
        skin = trimesh.Trimesh(model.skin_vertices[vertices], model.skin_triangles[
            model.organ_slice('skin_triangle', i)] - vertices.start, process=False)
        tets = trimesh.Trimesh(model.rest_positions, model.surface_triangles[
            model.organ_slice('triangle', i)], process=False)
        signed = trimesh.proximity.signed_distance(tets, skin.vertices)  # > 0 inside
        distance, outside = np.abs(signed), signed < -1e-9
        out[organ.name] = {
            'skin_vertices': len(skin.vertices), 'skin_triangles': len(skin.faces),
            'tet_surface_triangles': len(tets.faces),
            'closed_outward': bool(skin.is_watertight and skin.is_winding_consistent
                                   and skin.volume > 0),
            'skin_mean_edge_mm': round(1e3 * skin.edges_unique_length.mean(), 2),
            'max_distance_mm': round(1e3 * distance.max(), 3),
            'mean_distance_mm': round(1e3 * distance.mean(), 3),
            'max_outside_mm': round(1e3 * distance[outside].max(initial=0.0), 3),
            'max_inside_mm': round(1e3 * distance[~outside].max(initial=0.0), 3),
            'outside_share': round(float(outside.mean()), 3),
            'min_weight': round(float(model.skin_weights[vertices].min()), 3),
        }
    return out


def main() -> None:
    scene = Path(sys.argv[1]) if len(sys.argv) > 1 else REPO / 'config' / 'scenes' / 'default.yaml'
    block = block_model([0.1, 0.1, 0.03], 0.005, Material(5e3, 1060.0, 0.2, 0.05))
    result = {f'{scene.stem}/{k}': v for k, v in figures(model_for_scene(scene)).items()}
    result.update({f'block_5mm/{k}': v for k, v in figures(block).items()})
    print(json.dumps(result, indent=1))


if __name__ == '__main__':
    main()
