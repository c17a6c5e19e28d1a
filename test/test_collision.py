"""Tool-tissue contact (swept, no tunnelling) and tissue-tissue collision."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from soft_tissue_sim.building.assembly import OrganPart, assemble_model
from soft_tissue_sim.building.creation import block_model, box_tetmesh
from soft_tissue_sim.building.model import Material
from soft_tissue_sim.geometry.collision import TissueCollision, ToolContact
from soft_tissue_sim.geometry.tools import CapsuleTool, MeshTool, Pose, SphereTool

MATERIAL = Material(youngs_modulus=5000.0, density=1000.0, damping_ratio=0.1, bending_ratio=0.0)
SPEED = 0.5   # m/s, the fastest stroke the contact must follow
DT = 1e-3     # s


@pytest.fixture(scope='module')
def thin_block():
    """20 x 20 x 2 mm block, 1 mm edge: top and bottom surfaces 2 mm apart."""
    return block_model([0.02, 0.02, 0.002], 0.001, MATERIAL)


def _distance_to_segment(points, a, b):
    d = b - a
    t = np.clip((points - a) @ d / (d @ d), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * d), axis=1)


def _stroke(start, end, dt):
    """Poses along a straight stroke at SPEED, one per step of dt."""
    start, end = np.asarray(start), np.asarray(end)
    steps = math.ceil(np.linalg.norm(end - start) / (SPEED * dt))
    return [Pose(start + (end - start) * k / steps) for k in range(steps + 1)]


START, END = np.array([0.0003, 0.0002, 0.003]), np.array([0.0011, -0.0004, -0.004])


def test_candidates_are_the_free_surface_particles():
    model = block_model([0.01, 0.01, 0.004], 0.002, MATERIAL, fixed_below=-0.002)
    contact = ToolContact(model, SphereTool(0.001))
    surface = np.unique(model.surface_triangles)
    np.testing.assert_array_equal(contact.candidates, surface[~model.fixed[surface]])
    assert len(contact.candidates) < len(surface) < model.n_particles


def test_stroke_at_half_a_metre_per_second_finds_every_crossed_particle(thin_block):
    radius = 0.001  # a 2 mm sphere
    tool = SphereTool(radius)
    contact = ToolContact(thin_block, tool)
    rest = thin_block.rest_positions
    surface = contact.candidates
    crossed = set(surface[_distance_to_segment(rest[surface], START, END) < radius - 1e-9])
    assert len(crossed) >= 4  # top and bottom particles of at least two columns
    poses = _stroke(START, END, DT)
    seen = set()
    for before, after in zip(poses, poses[1:]):
        direction = (after.position - before.position) / np.linalg.norm(
            after.position - before.position)
        index, target, normal = contact.update(rest, before, after)
        # a particle the tool entered in this step (outside it at the start) ...
        outside_before = tool.signed_distance(before, rest[surface])[0] >= 0
        swept = _distance_to_segment(rest[surface], before.position, after.position) < radius
        entered = set(surface[outside_before & swept])
        assert entered <= set(index.tolist())
        # ... is on the tool surface, on its leading half, with the outward normal there
        new = np.isin(index, list(entered))
        offset = target[new] - after.position
        np.testing.assert_allclose(np.linalg.norm(offset, axis=1), radius, rtol=1e-9)
        assert np.all(offset @ direction > 0)
        np.testing.assert_allclose(normal[new], offset / radius, atol=1e-9)
        seen |= entered
    assert seen == crossed


@pytest.mark.parametrize('tool', [SphereTool(0.001), CapsuleTool(0.001, 0.01)],
                         ids=['sphere', 'capsule'])
def test_one_long_step_through_the_block_does_not_tunnel(thin_block, tool):
    """One step of 20 ms at 0.5 m/s: the tool passes through the whole block, yet every particle
    it crossed is found and carried on its leading face (a static query at the end finds none
    of them)."""
    contact = ToolContact(thin_block, tool)
    rest = thin_block.rest_positions
    surface = contact.candidates
    before, after = Pose(START), Pose(END)
    # brute force over 2000 intermediate poses: the particles the moving tool swallowed
    depth = np.min([tool.signed_distance(Pose(START + s * (END - START)), rest[surface])[0]
                    for s in np.linspace(0, 1, 2001)], axis=0)
    assert not np.any(np.abs(depth) < 1e-6)  # no borderline case
    crossed = surface[depth < 0]
    assert len(crossed) >= 4
    index, target, normal = contact.update(rest, before, after)
    np.testing.assert_array_equal(index, crossed)
    direction = (END - START) / np.linalg.norm(END - START)
    # what a static query at the end would do: miss them or push them out behind the tool
    inside_at_end, _, static_normal = tool.project(after, rest[crossed])
    wrong = ~inside_at_end | (static_normal @ direction <= 0.0)
    assert wrong.sum() >= len(crossed) // 2
    assert np.all(normal @ direction > 0.0)  # on the leading face: the side it came from
    sd, _, tool_normal = tool.signed_distance(after, target)
    np.testing.assert_allclose(sd, 0.0, atol=1e-12)
    np.testing.assert_allclose(normal, tool_normal, atol=1e-9)


def test_mesh_tool_sweep_agrees_with_the_sphere(thin_block):
    radius = 0.001
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    sphere = ToolContact(thin_block, SphereTool(radius))
    meshed = ToolContact(thin_block, MeshTool(mesh.vertices, mesh.faces))
    rest = thin_block.rest_positions
    for before, after in [(Pose(START), Pose(END)), (Pose(START), Pose(START + [0, 0, -0.0025]))]:
        index, target, normal = sphere.update(rest, before, after)
        index_m, target_m, normal_m = meshed.update(rest, before, after)
        np.testing.assert_array_equal(index_m, index)
        np.testing.assert_allclose(target_m, target, atol=2e-5)
        assert np.all(np.einsum('ij,ij->i', normal_m, normal) > 0.999)


def test_rotating_capsule_sweeps_particles_onto_its_leading_side():
    """A 20 mm capsule swings 90 degrees about its tip in one step, through points at 5-15 mm
    from the pivot: each is found on the side of the shaft that moves toward it."""
    tool = CapsuleTool(0.001, 0.02)
    pivot = np.array([0.0, 0.0, 0.0])
    before = Pose(pivot, [-math.sin(math.pi / 4), 0, 0, math.cos(math.pi / 4)])  # local z = +y
    after = Pose(pivot)                                                          # local z = +z
    np.testing.assert_allclose(before.rotation()[:, 2], [0, 1, 0], atol=1e-15)
    angles = np.radians([20.0, 45.0, 70.0])
    radii = np.array([0.005, 0.01, 0.015])
    points = np.array([[0.0, r * math.cos(a), r * math.sin(a)] for r, a in zip(radii, angles)])
    points = np.vstack([points, [[0.0, 0.012, -0.003]]])  # behind the start: never swept
    index, target, normal = tool.sweep(points, np.arange(4), before, after, skin=1e-9)
    assert index.tolist() == [0, 1, 2]
    # the shaft ends along +z and moved toward -y; the points are carried on its -y side
    assert np.all(target[:, 1] < 0) and np.all(normal[:, 1] < -0.99)
    # met where the shaft's side first touched them: sqrt(r^2 - radius^2) along it
    np.testing.assert_allclose(target[:, 2], np.sqrt(radii ** 2 - 0.001 ** 2), rtol=1e-6)
    np.testing.assert_allclose(tool.signed_distance(after, target)[0], 0.0, atol=1e-12)


def test_contact_persists_slides_without_friction_and_releases():
    block = block_model([0.02, 0.02, 0.01], 0.002, MATERIAL)
    tool = SphereTool(0.003)
    contact = ToolContact(block, tool)
    x = block.rest_positions.copy()
    above, pressed = Pose([0.0004, 0.0003, 0.009]), Pose([0.0004, 0.0003, 0.0065])
    index, target, _ = contact.update(x, above, pressed)
    assert len(index) >= 5
    x[index] = target
    # held still: the same particles, where they are
    again, target_again, _ = contact.update(x, pressed, pressed)
    np.testing.assert_array_equal(again, index)
    np.testing.assert_allclose(target_again, target, atol=1e-15)
    # a small sideways move: they slide to the closest surface point, they are not dragged
    moved = Pose(pressed.position + [0.0002, 0.0, 0.0])
    slid, target_slid, _ = contact.update(x, pressed, moved)
    held = np.isin(slid, index)
    inside, projected, _ = tool.project(moved, x[slid[held]])
    np.testing.assert_allclose(target_slid[held], np.where(inside[:, None], projected,
                                                            target_slid[held]), atol=1e-12)
    assert np.abs(target_slid[held] - (x[slid[held]] + [0.0002, 0, 0])).max() > 1e-5
    # lifted clear in one step: still touching, on the lifted tool's surface (the engine lets
    # go of what the tissue does not push onto the tool: test_engine)
    lifted, target_lifted, _ = contact.update(x, pressed, above)
    np.testing.assert_array_equal(lifted, index)
    np.testing.assert_allclose(target_lifted, tool.signed_distance(above, x[index])[1],
                               atol=1e-12)
    # what did not touch the tool at the start is not touched by a tool moving away
    assert len(contact.update(x + [0.0, 0.0, -1e-3], pressed, above)[0]) == 0


def test_tissue_that_moved_into_a_still_or_slowly_moving_tool_is_caught():
    """Between two steps the tissue moves into the tool, 0.2 mm deep: the particles the tool held
    and the free surface particles within 1.5 mm of it. The next query, with the tool still, lifting slowly or
    moving sideways, returns every particle inside the tool at the new pose, at the closest
    surface point there."""
    block = block_model([0.02, 0.02, 0.01], 0.002, MATERIAL)
    tool = SphereTool(0.003)
    contact = ToolContact(block, tool)
    x = block.rest_positions.copy()
    pressed = Pose([0.0004, 0.0003, 0.0065])
    index, target, normal = contact.update(x, Pose([0.0004, 0.0003, 0.009]), pressed)
    x[index] = target - 2e-4 * normal
    free = np.setdiff1d(contact.candidates, index)
    sd, surface, normals = tool.signed_distance(pressed, x[free])
    near = (sd > 0.0) & (sd < 1.5e-3)
    assert near.sum() >= 6
    x[free[near]] = surface[near] - 2e-4 * normals[near]
    moved = np.union1d(index, free[near])
    ends = {'still': pressed, 'lifting at 1 mm/s': Pose(pressed.position + [0, 0, 1e-6]),
            'lifting at 0.1 m/s': Pose(pressed.position + [0, 0, 1e-4]),
            'sideways at 0.1 m/s': Pose(pressed.position + [1e-4, 0, 0])}
    for case, end in ends.items():
        got, got_target, got_normal = contact.update(x, pressed, end)
        inside, surface, normals = tool.project(end, x[contact.candidates])
        expected = contact.candidates[inside]
        assert np.isin(moved, expected).all(), case  # 0.2 mm deep, the tool moved 0.1 mm
        assert np.isin(expected, got).all(), case
        row = np.searchsorted(got, expected)
        np.testing.assert_allclose(got_target[row], surface[inside], atol=1e-12, err_msg=case)
        np.testing.assert_allclose(got_normal[row], normals[inside], atol=1e-12, err_msg=case)


def test_tool_contact_is_deterministic(thin_block):
    rng = np.random.default_rng(3)
    x = thin_block.rest_positions + rng.normal(0, 1e-4, thin_block.rest_positions.shape)
    poses = _stroke(START, END, 3 * DT)
    runs = []
    for _ in range(2):
        contact, out = ToolContact(thin_block, CapsuleTool(0.001, 0.005)), []
        for before, after in zip(poses, poses[1:]):
            out.extend(a.tobytes() for a in contact.update(x, before, after))
        runs.append(out)
    assert runs[0] == runs[1]


# --- tissue against tissue --------------------------------------------------------------------

def _two_blocks(gap: float, top_size=(0.02, 0.02, 0.01), bottom_size=(0.03, 0.03, 0.01),
                edge=0.0025):
    """Organ 'top' above organ 'bottom', ``gap`` m between them (negative: overlap), grids
    offset sideways so that no vertex sits above another."""
    top_x, top_t = box_tetmesh(top_size, edge, center=[0, 0, gap / 2 + top_size[2] / 2])
    bottom_x, bottom_t = box_tetmesh(bottom_size, edge,
                                     center=[0.0007, 0.0004, -gap / 2 - bottom_size[2] / 2])
    parts = [OrganPart('top', top_x, top_t, MATERIAL), OrganPart('bottom', bottom_x, bottom_t,
                                                                 MATERIAL)]
    return assemble_model(parts, [], [], frame_id='scene', gravity=np.array([0, 0, -9.8]))


def _surface_of(model, organ):
    return np.unique(model.surface_triangles[model.organ_slice('triangle', organ)])


def _penetration(model, x, organ, other):
    """Deepest penetration (m, >= 0) of ``organ``'s surface particles into ``other``'s current
    surface, by trimesh (an independent signed distance: positive inside)."""
    triangles = model.surface_triangles[model.organ_slice('triangle', other)]
    mesh = trimesh.Trimesh(x, triangles, process=False)
    depth = trimesh.proximity.signed_distance(mesh, x[_surface_of(model, organ)])
    return max(0.0, float(depth.max()))


def test_particle_pushed_inside_another_organ_comes_back_out():
    model = _two_blocks(gap=0.001)
    collision = TissueCollision(model, tolerance=1e-4)
    x = model.rest_positions.copy()
    v = np.zeros_like(x)
    assert collision.resolve(x, v) == 0
    bottom_face = np.flatnonzero(np.isclose(x[:, 2], 0.0005) & (model.particle_organ == 0))
    i = bottom_face[np.argmin(np.linalg.norm(x[bottom_face, :2], axis=1))]
    x[i, 2] = -0.0015  # 1 mm inside the lower organ, whose top is at z = -0.5 mm
    v[i] = [0.1, 0.05, -0.2]
    x0, v0 = x.copy(), v.copy()
    assert collision.resolve(x, v) == 1
    np.testing.assert_allclose(x[i], [x0[i, 0], x0[i, 1], -0.0005], atol=1e-12)
    np.testing.assert_allclose(v[i], [0.1, 0.05, 0.0], atol=1e-12)  # inward part removed
    others = np.arange(len(x)) != i
    assert x[others].tobytes() == x0[others].tobytes()
    assert v[others].tobytes() == v0[others].tobytes()
    assert _penetration(model, x, 0, 1) <= 1e-4
    # a particle the caller holds (the tool's) is left alone (the lower organ's particles that
    # its spike now covers are pushed out of it instead)
    x[i, 2] = -0.0015
    collision.resolve(x, v, skip=np.array([i]))
    assert x[i, 2] == -0.0015


def test_overlapping_organs_are_separated_once_not_twice():
    model = _two_blocks(gap=0.001)
    collision = TissueCollision(model, tolerance=1e-4)
    x = model.rest_positions.copy()
    v = np.zeros_like(x)
    lower = model.particle_organ == 1
    x[lower, 2] += 0.0015  # the lower organ rises 1.5 mm: 0.5 mm into the upper one
    bottom_layer = (model.particle_organ == 0) & np.isclose(x[:, 2], 0.0005)
    x_before = x.copy()
    moved = collision.resolve(x, v)
    assert moved == bottom_layer.sum()  # the upper organ's bottom, not also the lower's top
    np.testing.assert_allclose(x[bottom_layer, 2], 0.001, atol=1e-12)
    assert x[lower].tobytes() == x_before[lower].tobytes()
    assert _penetration(model, x, 0, 1) <= 1e-4 and _penetration(model, x, 1, 0) <= 1e-4


def test_a_bump_into_the_other_organ_is_resolved_against_an_independent_check():
    model = _two_blocks(gap=0.0005, edge=0.002)
    collision = TissueCollision(model, tolerance=1e-4)
    x = model.rest_positions.copy()
    v = np.zeros_like(x)
    lower = np.flatnonzero(model.particle_organ == 1)
    r2 = np.sum((x[lower, :2] - [0.001, -0.002]) ** 2, axis=1)
    x[lower, 2] += 0.0012 * np.exp(-r2 / (2 * 0.004 ** 2))  # a smooth bump, 0.7 mm deep
    assert _penetration(model, x, 0, 1) > 5e-4 and _penetration(model, x, 1, 0) > 5e-4
    assert collision.resolve(x, v) > 0
    assert _penetration(model, x, 0, 1) <= 1e-4 + 1e-9
    assert _penetration(model, x, 1, 0) <= 1e-4 + 1e-9


def test_rest_overlap_is_kept_and_deeper_penetration_pushed_back_to_it():
    model = _two_blocks(gap=-0.0005)  # meshes overlap by 0.5 mm at rest (segmentation)
    collision = TissueCollision(model, tolerance=1e-4)
    x = model.rest_positions.copy()
    v = np.zeros_like(x)
    assert collision.resolve(x, v) == 0
    bottom_face = np.flatnonzero(np.isclose(x[:, 2], -0.00025) & (model.particle_organ == 0))
    i = bottom_face[np.argmin(np.linalg.norm(x[bottom_face, :2], axis=1))]
    x[i, 2] -= 0.0008
    assert collision.resolve(x, v) == 1
    np.testing.assert_allclose(x[i, 2], -0.00025, atol=1e-12)


def test_one_organ_or_distant_organs_cost_nothing():
    single = block_model([0.02, 0.02, 0.01], 0.0025, MATERIAL)
    collision = TissueCollision(single)
    x = single.rest_positions.copy()
    assert collision.candidates == 0 and collision.resolve(x, np.zeros_like(x)) == 0
    far = _two_blocks(gap=0.1)
    collision = TissueCollision(far)
    x = far.rest_positions.copy()
    x[far.particle_organ == 0, 2] -= 0.01  # 1 cm closer, still 9 cm apart
    assert collision.candidates == 0 and collision.resolve(x, np.zeros_like(x)) == 0
    assert collision.builds == 1


def test_tissue_collision_is_deterministic():
    model = _two_blocks(gap=0.0005, edge=0.002)
    rng = np.random.default_rng(11)
    noise = rng.normal(0.0, 4e-4, model.rest_positions.shape)
    results = []
    for _ in range(2):
        collision = TissueCollision(model)
        x, v = model.rest_positions + noise, np.ones_like(noise)
        counts = [collision.resolve(x, v) for _ in range(3)]
        results.append((counts, x.tobytes(), v.tobytes()))
    assert results[0] == results[1] and results[0][0][0] > 0
