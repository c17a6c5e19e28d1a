"""Quaternions and rotations (soft_tissue_sim.geometry.transforms) against independent formulas:
Rodrigues rotation matrices, elementary axis rotations, constant-speed interpolation; the compiled
copies the tool kernels use agree bit for bit; the bridge's import stays free of numba, fcl, trimesh."""
from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from soft_tissue_sim.geometry.tools import Pose
from soft_tissue_sim.geometry.transforms import (normalized_quaternion, quaternion_conjugate,
                                                 quaternion_from_rpy, quaternion_matrix,
                                                 quaternion_multiply, quaternion_slerp)

REPO = Path(__file__).resolve().parents[1]


def _random_unit_quaternion(rng):
    q = rng.normal(size=4)
    return q / np.linalg.norm(q)


def _about_axis(axis, angle):
    """(quaternion x y z w, Rodrigues rotation matrix) of ``angle`` rad about ``axis``."""
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    matrix = np.eye(3) + math.sin(angle) * k + (1 - math.cos(angle)) * k @ k
    return np.append(axis * math.sin(angle / 2), math.cos(angle / 2)), matrix


def _angle_between(a, b):
    """Rotation angle (rad) taking unit quaternion a to b."""
    return 2.0 * math.acos(min(1.0, abs(float(a @ b))))


def test_quaternion_matrix_is_the_rodrigues_rotation():
    rng = np.random.default_rng(0)
    for _ in range(20):
        q, matrix = _about_axis(rng.normal(size=3), rng.uniform(-math.pi, math.pi))
        r = quaternion_matrix(q)
        np.testing.assert_allclose(r, matrix, atol=1e-12)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)
        np.testing.assert_array_equal(quaternion_matrix(-q), r)  # q and -q: one rotation
    # columns are the rotated frame's axes: 90 degrees about z takes x to y
    np.testing.assert_allclose(quaternion_matrix(_about_axis([0, 0, 1], math.pi / 2)[0]),
                               [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)


def test_product_and_conjugate_compose_and_invert_rotations():
    rng = np.random.default_rng(1)
    for _ in range(20):
        a, b = _random_unit_quaternion(rng), _random_unit_quaternion(rng)
        np.testing.assert_allclose(quaternion_matrix(quaternion_multiply(a, b)),
                                   quaternion_matrix(a) @ quaternion_matrix(b), atol=1e-12)
        np.testing.assert_allclose(quaternion_matrix(quaternion_conjugate(a)),
                                   quaternion_matrix(a).T, atol=1e-12)
        np.testing.assert_allclose(quaternion_multiply(a, quaternion_conjugate(a)),
                                   [0, 0, 0, 1], atol=1e-15)


def test_rpy_is_roll_about_x_then_pitch_about_y_then_yaw_about_z():
    rng = np.random.default_rng(2)
    for roll, pitch, yaw in rng.uniform(-math.pi, math.pi, (20, 3)):
        expected = (_about_axis([0, 0, 1], yaw)[1] @ _about_axis([0, 1, 0], pitch)[1]
                    @ _about_axis([1, 0, 0], roll)[1])
        q = quaternion_from_rpy(roll, pitch, yaw)
        assert np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(quaternion_matrix(q), expected, atol=1e-12)
    np.testing.assert_allclose(quaternion_matrix(quaternion_from_rpy(math.pi / 2, 0, 0))
                               @ [0, 1, 0], [0, 0, 1], atol=1e-12)


def test_slerp_turns_at_constant_speed_along_the_shorter_arc():
    axis = [1.0, -2.0, 0.5]
    q0 = _about_axis(axis, 0.3)[0]
    q1 = _about_axis(axis, 2.3)[0]
    for s in np.linspace(0.0, 1.0, 11):
        q = quaternion_slerp(q0, q1, s)
        assert np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
        np.testing.assert_allclose(quaternion_matrix(q), _about_axis(axis, 0.3 + 2.0 * s)[1],
                                   atol=1e-12)
    # -q1 is the same rotation: the path is the same (shorter arc), not the long way round
    for s in (0.25, 0.5, 0.75):
        np.testing.assert_allclose(quaternion_matrix(quaternion_slerp(q0, -q1, s)),
                                   quaternion_matrix(quaternion_slerp(q0, q1, s)), atol=1e-12)
    far = _about_axis(axis, 0.3 + 1.9 * math.pi)[0]  # 1.9 pi the long way = 0.1 pi the short
    assert _angle_between(q0, quaternion_slerp(q0, far, 0.5)) == pytest.approx(0.05 * math.pi)
    # exact ends, as given (not negated, not renormalised); nearly equal rotations stay unit
    assert quaternion_slerp(q0, -q1, 1.0).tolist() == (-q1).tolist()
    assert quaternion_slerp(q0, q1, 0.0).tolist() == q0.tolist()
    near = _about_axis(axis, 0.3 + 1e-5)[0]
    mid = quaternion_slerp(q0, near, 0.5)
    assert np.linalg.norm(mid) == pytest.approx(1.0, abs=1e-15)
    assert _angle_between(q0, mid) == pytest.approx(0.5e-5, rel=1e-3)


def test_normalized_quaternion_refuses_what_is_not_a_rotation():
    np.testing.assert_allclose(normalized_quaternion([0.0, 0.0, 0.0, 2.0]), [0, 0, 0, 1])
    q = normalized_quaternion(np.array([1.0, 2.0, 3.0, 4.0]))
    assert q.dtype == np.float64 and np.linalg.norm(q) == pytest.approx(1.0, abs=1e-15)
    with np.errstate(over='ignore'):  # |q|^2 overflows for the last one
        for bad in ([0.0, 0.0, 0.0, 0.0], [math.nan, 0, 0, 1], [math.inf, 0, 0, 1], [1e200] * 4):
            assert normalized_quaternion(bad) is None
    # a norm range: about unit length only
    assert normalized_quaternion([0, 0, 0, 1.9], 0.5, 2.0) is not None
    assert normalized_quaternion([0, 0, 0, 2.1], 0.5, 2.0) is None
    assert normalized_quaternion([0, 0, 0, 0.4], 0.5, 2.0) is None
    with pytest.raises(ValueError):
        normalized_quaternion([0.0, 0.0, 1.0])


def test_compiled_copies_in_the_tool_kernels_agree_bit_for_bit():
    """Pose.rotation and Pose.interpolate run the numba-compiled transforms: the same numbers
    as the interpreter gives (interpolate normalises its result again, as every Pose does)."""
    rng = np.random.default_rng(3)
    for _ in range(50):
        a, b = _random_unit_quaternion(rng), _random_unit_quaternion(rng)
        s = float(rng.uniform())
        start, end = Pose(np.zeros(3), a), Pose(np.ones(3), b)
        np.testing.assert_array_equal(start.rotation(), quaternion_matrix(start.orientation))
        slerp = quaternion_slerp(start.orientation, end.orientation, s)
        np.testing.assert_array_equal(start.interpolate(end, s).orientation,
                                      Pose(np.zeros(3), slerp).orientation)


def test_the_bridge_mapping_imports_no_numba_fcl_or_trimesh():
    code = ('import sys, haptic_bridge.mapping; '
            'print(sorted(m for m in ("numba", "fcl", "trimesh") if m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], cwd=REPO, capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == '[]'
