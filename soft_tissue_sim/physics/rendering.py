"""The haptic rendering of the last physics step's contact: a local linear model of the feedback
force, F(x) = F0 + K (x - x0) for the tool reference point at x (scene frame, m; N; N/m), made
passive and projected onto a cone around F0, evaluated by a haptic loop at 1 kHz between physics
steps (multirate rendering, like SOFA's LCPForceFeedback).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from soft_tissue_sim.jit import JIT

#: degrees; half-angle of the cone around the last step's force within which the local linear
#: contact model renders (:meth:`LinearContactModel.force_at`)
RENDER_CONE_DEGREES = 45.0
_RENDER_SLOPE = math.tan(math.radians(RENDER_CONE_DEGREES))


@dataclass(frozen=True, eq=False)
class LinearContactModel:
    """Local linear model of the feedback force around the last physics step:
    F(x) = F0 + K (x - x0) for a tool reference point at x (scene frame, m).

    position : (3,) x0, m, the tool reference point of the step
    force : (3,) F0, N; torque : (3,) N m, held constant
    jacobian : (3, 3) K, N/m: the passive part of dF/dx, the change of the next step's force, which
        is evaluated before the free particles move (elastic part; the damping term follows the
        tool's velocity and stays in F0). Moving the tool by dx moves each held contact particle c
        by (n_c . dx) n_c (n_c the tool normal there), then the sliding sweeps of step 2 move it
        tangentially; each motion changes the forces on the held particles through the springs'
        stiffness matrices K_e (:func:`~.forces.spring_jacobian`), the particles out of contact
        staying where they are. Left out: the tool's curvature (a sideways motion also turns the
        normals, by dx / R on a sphere of radius R, and so the normal forces: about f_n / R of
        lateral stiffness per particle, 10% of K's largest entry in test/test_engine.py's press),
        and the damping's response to the sliding moves, which the real sweeps feel (4.5% of K's
        largest entry at zeta = 1). K is the nearest symmetric negative semidefinite matrix to its
        symmetric part: a conservative spring, so that rendering it is passive, like the contact
        compliance of SOFA's LCPForceFeedback.
    :meth:`force_at` renders F(x) projected onto the cone of forces within
    :data:`RENDER_CONE_DEGREES` of F0 (**choice**: the resultant of a frictionless contact lies
    among the tool normals of its contact particles, which tilt little over the short motion
    between two physics steps). A Euclidean projection onto a convex cone is 1-Lipschitz, so
    the rendered force is continuous in x and never stiffer than K; it never pulls the tool
    into the tissue, and it vanishes where the tool has withdrawn from the tissue (F(x) in the
    cone's polar cone), lateral terms of K included. K itself is passive; the projection is not
    exactly conservative where K is anisotropic (a loop along the cone's boundary can exchange a
    few per cent of |F| times its length), and the model is replaced at every physics step.
    Out of contact F0 and K are zero.
    """

    position: np.ndarray
    force: np.ndarray
    torque: np.ndarray
    jacobian: np.ndarray

    def force_at(self, position: np.ndarray) -> np.ndarray:
        """Feedback force (3,) N for the tool reference point at ``position`` (3,) m."""
        return self.wrench_at(position)[:3]

    def wrench_at(self, position: np.ndarray) -> np.ndarray:
        """Feedback force and torque (6,) N, N m for the tool reference point at ``position``
        (3,) m: the force of :meth:`force_at`, and the torque scaled by the ratio of that
        force's size to F0's (so that it too vanishes once the tool withdraws)."""
        out = np.empty(6)
        _render(self.position, self.force, self.torque, self.jacobian,
                np.asarray(position, np.float64), _RENDER_SLOPE, out)
        return out


@numba.njit(**JIT)
def _render(x0, force, torque, jacobian, position, slope, out):
    """:meth:`LinearContactModel.wrench_at` into out (6,): F = F0 + K (x - x0) projected onto
    the cone of half-angle atan(slope) around F0, and the torque scaled by |F| / |F0| (a numba
    kernel: the simulator answers every tool pose with it, at 1 kHz)."""
    f = force + jacobian @ (position - x0)
    norm = math.sqrt(force[0] * force[0] + force[1] * force[1] + force[2] * force[2])
    if norm == 0.0:
        out[:3] = f
        out[3:] = 0.0
        return
    u = force / norm
    along = f[0] * u[0] + f[1] * u[1] + f[2] * u[2]
    lateral = f - along * u
    across = math.sqrt(lateral[0] ** 2 + lateral[1] ** 2 + lateral[2] ** 2)
    if across <= slope * along:            # inside the cone
        out[:3] = f
    elif slope * across <= -along:         # in its polar cone: the projection is the apex
        out[:3] = 0.0
    else:
        along = (along + slope * across) / (1.0 + slope * slope)
        out[:3] = along * u + (slope * along / across) * lateral
    size = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2])
    out[3:] = torque * (size / norm)


@numba.njit(**JIT)
def _symmetric_eigen(a):
    """Eigenvalues (3,) and eigenvectors (columns of a (3, 3) orthogonal matrix) of a symmetric
    3x3 matrix by cyclic Jacobi rotations (Golub and Van Loan, 8.5), in place of LAPACK, whose
    call cost 20 us a step: a few sweeps bring the off-diagonal part below rounding."""
    a = a.copy()
    vectors = np.eye(3)
    scale = abs(a[0, 0]) + abs(a[1, 1]) + abs(a[2, 2]) + abs(a[0, 1]) + abs(a[0, 2]) \
        + abs(a[1, 2])
    for _ in range(32):
        if abs(a[0, 1]) + abs(a[0, 2]) + abs(a[1, 2]) <= 1e-17 * scale:
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            if a[p, q] == 0.0:
                continue
            theta = (a[q, q] - a[p, p]) / (2.0 * a[p, q])
            t = 1.0 / (abs(theta) + np.sqrt(theta * theta + 1.0))
            if theta < 0.0:
                t = -t
            c = 1.0 / np.sqrt(t * t + 1.0)
            s = t * c
            for k in range(3):  # a <- a J, then J^T a, with J the rotation in the (p, q) plane
                akp, akq = a[k, p], a[k, q]
                a[k, p] = c * akp - s * akq
                a[k, q] = s * akp + c * akq
            for k in range(3):
                apk, aqk = a[p, k], a[q, k]
                a[p, k] = c * apk - s * aqk
                a[q, k] = s * apk + c * aqk
            for k in range(3):
                vkp, vkq = vectors[k, p], vectors[k, q]
                vectors[k, p] = c * vkp - s * vkq
                vectors[k, q] = s * vkp + c * vkq
    return np.array([a[0, 0], a[1, 1], a[2, 2]]), vectors


@numba.njit(**JIT)
def passive(jacobian):
    """The nearest symmetric negative semidefinite matrix to the symmetric part of a 3x3
    force Jacobian: a conservative spring that rendering cannot draw energy from."""
    values, vectors = _symmetric_eigen(0.5 * (jacobian + jacobian.T))
    clamped = np.empty((3, 3))
    for i in range(3):  # V min(values, 0) V^T in loops: numba's @ calls BLAS, 10 us a step
        for j in range(3):
            total = 0.0
            for k in range(3):
                total += vectors[i, k] * min(values[k], 0.0) * vectors[j, k]
            clamped[i, j] = total
    return 0.5 * (clamped + clamped.T)
