"""Device -> scene mapping: round trips, rotation of force, workspace clamp, jump limit, clutch
(the quaternion functions it uses are tested in test_transforms.py)."""
import math

import numpy as np
import pytest

from haptic_bridge.mapping import DeviceMapping, MappingError, StampOrder
from soft_tissue_sim.geometry.transforms import quaternion_from_rpy, quaternion_matrix

IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def _random_unit_quaternion(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def test_map_and_unmap_round_trip():
    rng = np.random.default_rng(1)
    mapping = DeviceMapping(scale=2.5, rotation=quaternion_from_rpy(0.3, -0.7, 1.9),
                            offset=(0.1, -0.2, 0.05))
    for _ in range(20):
        p, q = rng.normal(size=3) * 0.1, _random_unit_quaternion(rng)
        ps, qs = mapping.map_pose(p, q)
        pd, qd = mapping.unmap_pose(ps, qs)
        np.testing.assert_allclose(pd, p, atol=1e-12)
        np.testing.assert_allclose(np.abs(qd @ q), 1.0, atol=1e-12)


def test_scale_rotation_offset_place_the_tool():
    # device x -> scene y (yaw 90 degrees), 2 scene metres per device metre, origin at (1, 0, 0)
    mapping = DeviceMapping(scale=2.0, rotation=quaternion_from_rpy(0, 0, math.pi / 2),
                            offset=(1.0, 0.0, 0.0))
    tool = mapping.update(np.array([0.1, 0.0, 0.0]), IDENTITY)
    np.testing.assert_allclose(tool.position, [1.0, 0.2, 0.0], atol=1e-12)
    np.testing.assert_allclose(quaternion_matrix(tool.quaternion) @ [1, 0, 0], [0, 1, 0],
                               atol=1e-12)
    assert not (tool.clamped or tool.jumped or tool.held)


def test_force_is_rotated_into_the_device_frame_and_not_scaled_by_position_scale():
    mapping = DeviceMapping(scale=4.0, rotation=quaternion_from_rpy(0, 0, math.pi / 2))
    # a scene force along +y is, in the device frame, along +x (device x maps to scene y)
    force, torque = mapping.force_to_device(np.array([0.0, 1.5, 0.0]), np.array([0.0, 0.0, 0.2]))
    np.testing.assert_allclose(force, [1.5, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(torque, [0.0, 0.0, 0.2], atol=1e-12)
    scaled = DeviceMapping(scale=4.0, force_scale=0.25)
    np.testing.assert_allclose(scaled.force_to_device(np.array([0.0, 0.0, 2.0]), np.zeros(3))[0],
                               [0.0, 0.0, 0.5])


def test_force_back_in_the_device_frame_matches_the_scene_force_through_the_map():
    # A force in the scene frame, taken to the device and mapped back by R, is the same vector.
    rng = np.random.default_rng(2)
    mapping = DeviceMapping(rotation=_random_unit_quaternion(rng))
    f_scene = rng.normal(size=3)
    f_device, _ = mapping.force_to_device(f_scene, np.zeros(3))
    np.testing.assert_allclose(mapping.matrix @ f_device, f_scene, atol=1e-12)
    assert np.linalg.norm(f_device) == pytest.approx(np.linalg.norm(f_scene))


def test_workspace_clamp_in_the_scene_frame():
    mapping = DeviceMapping(scale=1.0, workspace_min=(-0.1, -0.1, 0.0),
                            workspace_max=(0.1, 0.1, 0.2))
    tool = mapping.update(np.array([0.5, -0.05, -1.0]), IDENTITY)
    np.testing.assert_allclose(tool.position, [0.1, -0.05, 0.0])
    assert tool.clamped
    assert not mapping.update(np.array([0.09, -0.05, 0.01]), IDENTITY).clamped


def test_pose_jump_is_approached_at_max_step_per_sample():
    mapping = DeviceMapping(max_step=0.01)
    mapping.update(np.zeros(3), IDENTITY)
    positions = [mapping.update(np.array([0.0, 0.0, 0.035]), IDENTITY) for _ in range(5)]
    np.testing.assert_allclose([t.position[2] for t in positions],
                               [0.01, 0.02, 0.03, 0.035, 0.035], atol=1e-12)
    assert [t.jumped for t in positions] == [True, True, True, False, False]


def test_clutch_holds_the_tool_and_release_does_not_jump():
    mapping = DeviceMapping(scale=2.0, rotation=quaternion_from_rpy(0.2, 0.1, -0.4),
                            offset=(0.0, 0.0, 0.1))
    before = mapping.update(np.array([0.01, 0.02, 0.03]), IDENTITY)
    # the stylus moves and turns while the clutch is held: the tool stays
    turned = quaternion_from_rpy(0.0, 0.5, 0.0)
    for p in ([0.03, 0.0, 0.0], [0.06, -0.04, 0.01]):
        held = mapping.update(np.array(p), turned, clutch=True)
        assert held.held
        np.testing.assert_array_equal(held.position, before.position)
        np.testing.assert_array_equal(held.quaternion, before.quaternion)
    # released at a new stylus pose: the tool is where it was held
    released = mapping.update(np.array([0.06, -0.04, 0.01]), turned)
    np.testing.assert_allclose(released.position, before.position, atol=1e-12)
    np.testing.assert_allclose(abs(released.quaternion @ before.quaternion), 1.0, atol=1e-12)
    # and then follows the stylus relative to the new anchor, with the same scale and rotation
    moved = mapping.update(np.array([0.07, -0.04, 0.01]), turned)
    np.testing.assert_allclose(moved.position - before.position,
                               2.0 * mapping.matrix @ [0.01, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize('kwargs', [
    {'scale': 0.0}, {'scale': math.nan}, {'force_scale': -1.0}, {'rotation': (0, 0, 0, 0)},
    {'workspace_min': (0, 0, 1), 'workspace_max': (1, 1, 0)}, {'max_step': 0.0},
])
def test_bad_mappings_are_refused(kwargs):
    with pytest.raises(MappingError):
        DeviceMapping(**kwargs)


def test_a_stamp_that_goes_back_is_refused_while_poses_are_fresh_then_starts_a_timeline():
    ms = 1_000_000
    order = StampOrder(timeout_ns=50 * ms)
    assert order.accept(1000 * ms, 0)
    assert not order.accept(999 * ms, 10 * ms)            # back by 1 ms, poses fresh
    assert order.accept(0, 20 * ms)                       # unstamped: taken, keeps the stamp
    assert order.last_stamp == 1000 * ms
    assert not order.accept(5 * ms, 70 * ms)              # 50 ms after the last one taken
    assert order.accept(5 * ms, 71 * ms)                  # stale for longer: a new timeline
    assert order.last_stamp == 5 * ms and not order.accept(4 * ms, 72 * ms)
