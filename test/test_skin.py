"""The skin: smooth closed surfaces bound to the tets by barycentric weights."""
from pathlib import Path

import numpy as np
import pytest
import trimesh
import yaml

from soft_tissue_sim.building import skin
from soft_tissue_sim.building.assembly import OrganPart, assemble_model
from soft_tissue_sim.building.builder import build, model_for_scene
from soft_tissue_sim.building.creation import block_model, box_tetmesh
from soft_tissue_sim.building.model import Material, TissueModel
from soft_tissue_sim.building.scene import load as load_scene

MATERIAL = Material(5e3, 1000.0, 0.2, 0.05)
DEFAULT = Path(__file__).resolve().parents[1] / 'config' / 'scenes' / 'default.yaml'


@pytest.fixture(scope='module')
def default_model() -> TissueModel:
    return model_for_scene(DEFAULT)


def organ_skin(model: TissueModel, organ: int) -> trimesh.Trimesh:
    """The skin of one organ as its own mesh (indices made local)."""
    vertices = model.organ_slice('skin_vertex', organ)
    triangles = model.skin_triangles[model.organ_slice('skin_triangle', organ)]
    return trimesh.Trimesh(model.skin_vertices[vertices], triangles - vertices.start,
                           process=False)


def assert_skin_bound(model: TissueModel) -> None:
    """Every organ's skin is closed and outward, bound to its own organ's particles, with weights
    that sum to 1 and reproduce its rest positions."""
    assert model.skin_vertex_offsets[-1] == len(model.skin_vertices) == len(model.skin_weights)
    assert model.skin_triangle_offsets[-1] == len(model.skin_triangles)
    np.testing.assert_allclose(model.skin_weights.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    rebuilt = skin.interpolate(model.rest_positions, model.skin_particles, model.skin_weights)
    assert np.abs(rebuilt - model.skin_vertices).max() <= 1e-12
    assert model.skin_weights.min() >= skin.MIN_WEIGHT - 1e-12
    tets = {tuple(sorted(t)) for t in model.tets.tolist()}
    assert {tuple(sorted(p)) for p in model.skin_particles.tolist()} <= tets
    for organ in range(len(model.organs)):
        vertices = model.organ_slice('skin_vertex', organ)
        triangles = model.skin_triangles[model.organ_slice('skin_triangle', organ)]
        assert triangles.min() >= vertices.start and triangles.max() < vertices.stop
        assert np.all(model.particle_organ[model.skin_particles[vertices]] == organ)
        mesh = organ_skin(model, organ)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
        assert len(np.unique(triangles)) == vertices.stop - vertices.start  # no stray vertex


def test_weights_of_points_in_a_tet_lie_in_0_1_and_outside_reproduce_the_point():
    corners = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.02, 0.0], [0.0, 0.0, 0.03]])
    rng = np.random.default_rng(3)
    inside = rng.dirichlet(np.ones(4), size=200)
    points = inside @ corners
    weights = skin.barycentric(np.broadcast_to(corners, (200, 4, 3)), points)
    np.testing.assert_allclose(weights, inside, atol=1e-12)
    assert weights.min() >= -1e-15 and weights.max() <= 1 + 1e-15
    outside = np.array([[0.02, 0.02, 0.02], [-0.001, 0.003, 0.004]])
    weights = skin.barycentric(np.broadcast_to(corners, (2, 4, 3)), outside)
    assert np.all(weights.min(axis=1) < 0)
    np.testing.assert_allclose(weights.sum(axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(skin.interpolate(corners, np.tile(np.arange(4), (2, 1)), weights),
                               outside, atol=1e-15)


def test_points_are_located_in_the_tet_that_contains_them():
    positions, tets = box_tetmesh([0.04, 0.03, 0.02], 0.005)
    rng = np.random.default_rng(7)
    points = rng.uniform([-0.02, -0.015, -0.01], [0.02, 0.015, 0.01], size=(5000, 3))  # 2 CHUNKs
    tet, weights = skin.locate(positions, tets, points)
    assert weights.min() >= -1e-12 and weights.max() <= 1 + 1e-12
    np.testing.assert_allclose(skin.barycentric(positions[tets[tet]], points), weights, atol=0)
    # just outside a face: the tet under it, the weight of the corner opposite slightly negative
    above = np.array([[0.0012, 0.0031, 0.0102]])
    tet, weights = skin.locate(positions, tets, above)
    assert -0.1 < weights.min() < 0 and np.isclose(weights.sum(), 1.0, atol=1e-15)
    np.testing.assert_allclose(skin.interpolate(positions, tets[tet], weights), above, atol=1e-15)


def test_a_skin_vertex_far_outside_its_tet_is_moved_toward_it_and_noted():
    positions, tets = box_tetmesh([0.02, 0.02, 0.02], 0.01)
    far = np.array([[0.0, 0.0, 0.02], [0.003, 0.001, 0.0]])   # 10 mm above the top, and inside
    particles, weights, vertices, notes = skin.attach(positions, tets, far)
    assert weights[0].min() == pytest.approx(skin.MIN_WEIGHT, abs=1e-12)
    assert 0.01 < vertices[0, 2] < 0.02
    np.testing.assert_array_equal(vertices[1], far[1])
    np.testing.assert_allclose(skin.interpolate(positions, particles, weights), vertices,
                               atol=1e-15)
    assert len(notes) == 1 and notes[0].startswith('skin: 1 of 2 vertices lay more than')


def test_a_block_gets_its_boundary_subdivided_once_as_skin():
    model = block_model([0.04, 0.03, 0.02], 0.005, MATERIAL, fixed_below=-0.01)
    assert_skin_bound(model)
    boundary_vertices = len(np.unique(model.surface_triangles))
    assert len(model.skin_triangles) == 4 * len(model.surface_triangles)
    assert len(model.skin_vertices) > 3 * boundary_vertices   # finer than the particles
    # it lies on the boundary: inside the closed tet surface's bounds, on a face of the box
    on_face = np.isclose(np.abs(model.skin_vertices), [0.02, 0.015, 0.01], atol=1e-15).any(axis=1)
    assert on_face.all()
    assert model.skin_weights.min() >= -1e-15


def test_a_hand_made_skin_is_bound_and_kept_apart_per_organ():
    x, t = box_tetmesh([0.02, 0.02, 0.02], 0.005)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.0095)
    parts = [OrganPart('a', x, t, MATERIAL, skin_vertices=ball.vertices,
                       skin_triangles=ball.faces),
             OrganPart('b', x + [0.05, 0.0, 0.0], t, MATERIAL)]
    model = assemble_model(parts, [], [], 'scene', np.zeros(3))
    assert_skin_bound(model)
    np.testing.assert_array_equal(model.skin_vertices[model.organ_slice('skin_vertex', 0)],
                                  ball.vertices)
    assert model.skin_weights[model.organ_slice('skin_vertex', 0)].min() >= -1e-12  # inside
    open_ball = OrganPart('a', x, t, MATERIAL, skin_vertices=ball.vertices,
                          skin_triangles=ball.faces[1:])
    with pytest.raises(ValueError, match='a: its skin is not one closed, outward-wound surface'):
        assemble_model([open_ball], [], [], 'scene', np.zeros(3))


def test_the_default_scene_has_a_closed_skin_per_soft_organ_near_its_tets(default_model):
    assert_skin_bound(default_model)
    for organ, spec in zip(range(len(default_model.organs)), load_scene(DEFAULT).organs):
        tets = trimesh.Trimesh(default_model.rest_positions, default_model.surface_triangles[
            default_model.organ_slice('triangle', organ)], process=False)
        mesh = organ_skin(default_model, organ)
        assert len(mesh.faces) > 2 * len(tets.faces)                          # finer
        assert mesh.volume == pytest.approx(tets.volume, rel=0.03)
        _, distance, _ = trimesh.proximity.closest_point(tets, mesh.vertices)
        assert distance.mean() < 0.05 * spec.resolution and distance.max() < spec.resolution / 2
        assert mesh.edges_unique_length.mean() < spec.resolution / 2.5


def test_real_organ_meshes_get_closed_skins_near_their_tets(shared_data, tmp_path):
    organs = [('liver', shared_data / 'sofa/liver.msh', 'cm'),             # tet mesh
              ('gallbladder', shared_data / 'lapgym/gallbladder_visual.stl', 'mm')]  # surface
    path = tmp_path / 'scene.yaml'
    path.write_text(yaml.safe_dump({'name': 'real', 'organs': [
        {'name': name, 'source': {'mesh': str(mesh), 'units': units}, 'resolution': 0.006,
         'material': {'E': 5000, 'rho': 1000, 'zeta': 0.1}} for name, mesh, units in organs]}))
    model = model_for_scene(path)
    assert_skin_bound(model)
    for organ in range(2):
        tets = trimesh.Trimesh(model.rest_positions, model.surface_triangles[
            model.organ_slice('triangle', organ)], process=False)
        _, distance, _ = trimesh.proximity.closest_point(tets, organ_skin(model, organ).vertices)
        assert distance.max() < 0.003
    liver = model.organ_slice('skin_vertex', 0)
    assert model.skin_weights[liver].min() >= -1e-12    # the subdivided boundary: on the tets


def test_a_surface_mesh_source_gets_its_skin_from_the_source(tmp_path):
    ball = trimesh.creation.icosphere(subdivisions=5, radius=30.0)   # mm, 1 mm edges
    ball.export(tmp_path / 'ball.stl')
    path = tmp_path / 'scene.yaml'
    path.write_text(yaml.safe_dump({'name': 'ball', 'organs': [{
        'name': 'ball', 'source': {'mesh': str(tmp_path / 'ball.stl'), 'units': 'mm'},
        'material': {'E': 5000, 'rho': 1000, 'zeta': 0.1}, 'resolution': 0.012}]}))
    first = build(load_scene(path))
    assert_skin_bound(first)
    radii = np.linalg.norm(first.skin_vertices, axis=1)
    assert np.abs(radii - 0.03).max() < 3e-4              # on the source sphere, not the tets
    assert 0.003 < organ_skin(first, 0).edges_unique_length.mean() < 0.005   # about 12 mm / 3
    assert any(n.startswith('skin: decimated') for n in first.organs[0].notes)
    assert build(load_scene(path)).hash == first.hash     # deterministic
