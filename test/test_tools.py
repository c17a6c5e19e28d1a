"""Tool shapes: poses, projection onto sphere, capsule and mesh tools against analytic geometry,
and the tool configuration."""
from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from soft_tissue_sim.errors import InputError
from soft_tissue_sim.geometry.tools import (CapsuleTool, MeshTool, Pose, SphereTool,
                                            ToolConfigError, tool_from_config)

RNG_SEED = 7


def _quaternion(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    return np.append(axis * math.sin(angle / 2), math.cos(angle / 2))


def _analytic_segment(points, start, end, radius):
    """Independent reference: signed distance, closest surface point and normal of a capsule."""
    axis = end - start
    length2 = axis @ axis
    t = np.zeros(len(points)) if length2 == 0 else np.clip((points - start) @ axis / length2, 0, 1)
    closest = start + t[:, None] * axis
    offset = points - closest
    distance = np.linalg.norm(offset, axis=1)
    normal = offset / distance[:, None]
    return distance - radius, closest + radius * normal, normal


def _check_projection(tool, pose, points, sd, surface, normal, atol=1e-12):
    inside, projected, normals = tool.project(pose, points)
    np.testing.assert_array_equal(inside, sd < 0)
    np.testing.assert_allclose(projected[inside], surface[inside], atol=atol)
    np.testing.assert_allclose(normals[inside], normal[inside], atol=1e-9)
    np.testing.assert_array_equal(projected[~inside], points[~inside])
    np.testing.assert_array_equal(normals[~inside], 0.0)
    np.testing.assert_allclose(np.linalg.norm(normals[inside], axis=1), 1.0, atol=1e-12)
    return inside


def test_pose_rotation_normalisation_and_interpolation():
    pose = Pose([1.0, 2.0, 3.0], 2.0 * _quaternion([0, 0, 1], math.pi / 2))
    np.testing.assert_allclose(np.linalg.norm(pose.orientation), 1.0)
    np.testing.assert_allclose(pose.rotation(), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)
    np.testing.assert_allclose(pose.to_scene([[1.0, 0.0, 0.0]]), [[1.0, 3.0, 3.0]])
    np.testing.assert_allclose(pose.to_local(pose.to_scene([[0.1, 0.2, 0.3]])), [[0.1, 0.2, 0.3]])
    start, end = Pose([0, 0, 0]), Pose([1, 0, 0], _quaternion([1, 0, 0], 2.0))
    assert start.interpolate(end, 0.0).position.tolist() == [0, 0, 0]
    assert end.interpolate(start, 0.0) is not None
    half = start.interpolate(end, 0.5)
    np.testing.assert_allclose(half.position, [0.5, 0, 0])
    np.testing.assert_allclose(half.orientation, _quaternion([1, 0, 0], 1.0), atol=1e-12)
    assert start.interpolate(end, 1.0) is end
    for bad in ([np.nan, 0, 0], [0, 0, 0, 0]):
        with pytest.raises(InputError):
            Pose([0, 0, 0], bad) if len(bad) == 4 else Pose(bad)


def test_sphere_projection_matches_analytic():
    rng = np.random.default_rng(RNG_SEED)
    tool = SphereTool(0.002)
    pose = Pose([0.01, -0.02, 0.03], _quaternion([1, 2, 3], 0.7))
    points = pose.position + rng.uniform(-0.004, 0.004, (2000, 3))
    sd, surface, normal = _analytic_segment(points, pose.position, pose.position, 0.002)
    inside = _check_projection(tool, pose, points, sd, surface, normal)
    assert 100 < inside.sum() < 1900
    got_sd, got_surface, got_normal = tool.signed_distance(pose, points)
    np.testing.assert_allclose(got_sd, sd, atol=1e-15)
    # outward: the normal points from the centre through the surface point
    assert np.all(np.einsum('ij,ij->i', got_surface - pose.position, got_normal) > 0)
    assert tool.bounding_radius == 0.002 and tool.min_thickness == 0.004


def test_capsule_projection_matches_analytic_with_reference_at_the_tip_centre():
    rng = np.random.default_rng(RNG_SEED)
    radius, length = 0.0015, 0.02
    tool = CapsuleTool(radius, length)
    pose = Pose([0.0, 0.01, -0.01], _quaternion([0.3, -1, 0.5], 1.1))
    axis = pose.rotation()[:, 2]
    start, end = pose.position, pose.position + length * axis
    points = (start + rng.uniform(0, 1, (3000, 1)) * (end - start) * 1.3 - 0.15 * (end - start)
              + rng.uniform(-0.003, 0.003, (3000, 3)))
    sd, surface, normal = _analytic_segment(points, start, end, radius)
    inside = _check_projection(tool, pose, points, sd, surface, normal)
    assert 300 < inside.sum() < 2700
    # the tool tip lies radius below the reference point along -z, the back end at length + radius
    tip, back = start - radius * axis, end + radius * axis
    inside, _, _ = tool.project(pose, np.array([tip + 1e-6 * axis, tip - 1e-6 * axis,
                                                back - 1e-6 * axis, back + 1e-6 * axis]))
    assert inside.tolist() == [True, False, True, False]
    assert tool.bounding_radius == pytest.approx(length + radius)


def test_mesh_tool_matches_sphere_tool_within_mesh_tolerance():
    radius = 0.002
    mesh = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    tool, sphere = MeshTool(mesh.vertices, mesh.faces), SphereTool(radius)
    # faces are chords of the sphere: they lie inside it by at most this much
    tolerance = radius * (1 - np.cos(np.max(mesh.edges_unique_length) / radius))
    rng = np.random.default_rng(RNG_SEED)
    pose = Pose([0.02, 0.0, -0.01], _quaternion([0, 1, 1], 2.5))
    points = pose.position + rng.uniform(-1.6 * radius, 1.6 * radius, (1500, 3))
    sd, surface, normal = sphere.signed_distance(pose, points)
    got_sd, got_surface, got_normal = tool.signed_distance(pose, points)
    np.testing.assert_allclose(got_sd, sd, atol=tolerance)
    # surface points lie on the facets (between the sphere and its chords), |sd| from the point
    on = np.linalg.norm(got_surface - pose.position, axis=1)
    assert np.all((on > radius - tolerance) & (on < radius + 1e-12))
    np.testing.assert_allclose(np.linalg.norm(points - got_surface, axis=1), np.abs(got_sd),
                               atol=1e-15)
    clear = np.abs(sd) > tolerance
    inside, projected, normals = tool.project(pose, points)
    np.testing.assert_array_equal(inside[clear], sd[clear] < 0)
    assert inside[clear].sum() > 150
    deep = inside & (sd < -0.2 * radius)
    assert np.all(np.einsum('ij,ij->i', normals[deep], normal[deep]) > 0.99)
    np.testing.assert_allclose(np.linalg.norm(normals[inside], axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(projected[~inside], points[~inside])
    assert tool.bounding_radius == pytest.approx(radius)
    assert tool.min_thickness == pytest.approx(2 * radius, rel=0.01)


def test_mesh_tool_classifies_a_non_convex_torus():
    major, minor = 0.01, 0.003
    mesh = trimesh.creation.torus(major, minor, major_sections=64, minor_sections=32)
    tool = MeshTool(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(RNG_SEED)
    points = rng.uniform(-0.014, 0.014, (3000, 3)) * [1, 1, 0.3]
    points = np.vstack([points, [[0, 0, 0], [0.0069, 0, 0], [0.0071, 0, 0]]])  # hole, edges
    ring = np.hypot(points[:, 0], points[:, 1])
    exact = np.hypot(ring - major, points[:, 2]) - minor
    clear = np.abs(exact) > 2e-4  # faceting
    inside, surface, normal = tool.project(Pose([0, 0, 0]), points)
    np.testing.assert_array_equal(inside[clear], exact[clear] < 0)
    assert inside[-3:].tolist() == [False, False, True]
    assert 300 < inside.sum() < 2700
    # outward normals on the torus: away from the core circle
    inside = inside & (ring > 0)
    core = np.column_stack([points[inside, :2] / ring[inside, None] * major,
                            np.zeros(inside.sum())])
    assert np.all(np.einsum('ij,ij->i', surface[inside] - core, normal[inside]) > 0)


def _icosphere_tool(radius: float) -> MeshTool:
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    return MeshTool(mesh.vertices, mesh.faces)


#: A sphere, a capsule whose tip hemisphere is that sphere (the shaft runs up, away from the
#: particles) and a 1280-triangle mesh of it: the same contact below the reference point.
ROUND_TOOLS = [SphereTool(0.006), CapsuleTool(0.006, 0.02), _icosphere_tool(0.006)]
ROUND_IDS = ['sphere', 'capsule', 'mesh']


@pytest.mark.parametrize('tool', ROUND_TOOLS, ids=ROUND_IDS)
def test_sweep_keeps_particles_already_deep_inside_a_still_or_slowly_moving_tool(tool):
    """Reported: moved 1 um, a 6 mm sphere returned only one of three particles 2-4 mm deep in
    it (the others were set onto its surface at the start pose, which the tool then left). Every
    particle inside the tool at the end pose is returned, at its closest surface point there."""
    points = np.array([[0, 0, 0.0101], [0.003, 0, 0.0105], [0, 0.002, 0.012]])
    start = Pose([0, 0, 0.012])
    ends = [start, Pose([0, 0, 0.012 + 1e-6]), Pose([2e-5, -1e-5, 0.012 - 3e-5]),
            Pose([0, 0, 0.012], _quaternion([1, 0, 0], 1e-3))]
    for end in ends:
        index, target, normal = tool.sweep(points, np.arange(3), start, end, 1e-9)
        assert index.tolist() == [0, 1, 2]
        inside, surface, normals = tool.project(end, points)
        assert inside.all()
        np.testing.assert_allclose(target, surface, atol=1e-12)
        np.testing.assert_allclose(normal, normals, atol=1e-12)


@pytest.mark.parametrize('tool', ROUND_TOOLS, ids=ROUND_IDS)
def test_sweep_keeps_a_deep_particle_the_tool_draws_back_from_over_several_substeps(tool):
    """The tool goes up 4 mm in one step (several sub-steps): a particle 1 mm below its centre
    slides down off the surface it left behind, yet is still 1 mm deep at the end pose: kept,
    on the bottom of the tool. One 2.5 mm below the centre is 0.5 mm out at the end: kept too,
    at the closest surface point to it (whether the tissue follows the tool there is the
    engine's release rule). One that did not touch the tool at the start is not."""
    points = np.array([[0.0, 0.0, -0.001], [0.0, 0.0, -0.0025], [0.0, 0.0, -0.0061]])
    start, end = Pose([0.0, 0.0, 0.0]), Pose([0.0, 0.0, 0.004])
    index, target, normal = tool.sweep(points, np.arange(3), start, end, 1e-9)
    assert index.tolist() == [0, 1]
    _, surface, normals = tool.signed_distance(end, points[:2])
    np.testing.assert_allclose(target, surface, atol=1e-12)
    np.testing.assert_allclose(normal, normals, atol=1e-12)
    np.testing.assert_allclose(target, [[0.0, 0.0, -0.002]] * 2, atol=2e-4)  # mesh: its facets
    assert np.all(normal @ [0, 0, -1] > 0.99)


def test_non_watertight_or_bad_meshes_are_refused(tmp_path):
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.002)
    with pytest.raises(ToolConfigError, match='not watertight'):
        MeshTool(mesh.vertices, mesh.faces[1:])
    path = tmp_path / 'open.stl'
    trimesh.Trimesh(mesh.vertices, mesh.faces[3:]).export(path)
    with pytest.raises(ToolConfigError, match=r'tool: .*open\.stl.*not watertight'):
        tool_from_config({'shape': 'mesh', 'path': str(path)})
    with pytest.raises(ToolConfigError, match='non-finite'):
        MeshTool(np.where(mesh.vertices > 0.0019, np.nan, mesh.vertices), mesh.faces)
    flipped = MeshTool(mesh.vertices, mesh.faces[:, ::-1])  # wound inward: turned outward
    assert flipped.project(Pose([0, 0, 0]), np.zeros((1, 3)))[0].tolist() == [True]


def test_tool_from_config(tmp_path):
    sphere = tool_from_config({'shape': 'sphere', 'radius': 0.005})
    assert isinstance(sphere, SphereTool) and sphere.radius == 0.005
    capsule = tool_from_config({'shape': 'capsule', 'radius': 0.002, 'length': 0.03})
    assert isinstance(capsule, CapsuleTool) and capsule.bounding_radius == pytest.approx(0.032)
    trimesh.creation.box([4.0, 6.0, 10.0]).export(tmp_path / 'probe.stl')  # millimetres
    mesh = tool_from_config({'shape': 'mesh', 'path': 'probe.stl', 'units': 'mm'},
                            base=tmp_path)
    assert isinstance(mesh, MeshTool)
    assert mesh.bounding_radius == pytest.approx(0.5 * math.sqrt(16 + 36 + 100) * 1e-3)
    assert mesh.min_thickness == pytest.approx(0.004)
    bad = [
        ({'radius': 0.005}, r'tool\.shape must be one of'),
        ({'shape': 'cone'}, r'tool\.shape must be one of'),
        ({'shape': 'sphere'}, r'tool\.radius is missing'),
        ({'shape': 'sphere', 'radius': -1.0}, r'tool\.radius must be a positive'),
        ({'shape': 'sphere', 'radius': 'big'}, r'tool\.radius must be a positive'),
        ({'shape': 'sphere', 'radius': True}, r'tool\.radius must be a positive'),
        ({'shape': 'capsule', 'radius': 0.002}, r'tool\.length is missing'),
        ({'shape': 'capsule', 'radius': 0.002, 'length': math.inf}, r'tool\.length must be'),
        ({'shape': 'sphere', 'radius': 100.0}, r'tool\.radius must be .* at most 0\.5'),
        ({'shape': 'mesh', 'path': 'probe.stl'}, r'reaches 6\.16 m .* another unit'),   # in mm
        ({'shape': 'sphere', 'radius': 0.002, 'length': 0.01}, r'tool\.length is not a field'),
        ({'shape': 'mesh', 'path': 'probe.stl', 'units': 'inch'}, r'tool\.units must be one of'),
        ({'shape': 'mesh', 'path': 'absent.stl'}, r'tool: .*absent\.stl: cannot read'),
        ({'shape': 'mesh', 'path': 3}, r'tool\.path must be a file name'),
    ]
    for cfg, message in bad:
        with pytest.raises(ToolConfigError, match=message):
            tool_from_config(cfg, base=tmp_path)
    with pytest.raises(ToolConfigError, match=r'scene\.tool must be a mapping'):
        tool_from_config(['sphere'], where='scene.tool')
