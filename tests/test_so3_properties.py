"""Property tests (hypothesis) of the rotation algebra and the pose task space: round trips over the whole
group, angles up to pi included (where ``log`` once returned angles off by 3 radians), finite derivatives."""

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from diffeocal.core import so3
from diffeocal.core.taskspace import Poses

# Deterministic and without a database: the same examples on every machine and run.
SETTINGS = settings(max_examples=200, deadline=None, derandomize=True, database=None)
# Compiled once: an example then costs microseconds, not the dispatch of every operation.
exp, log = jax.jit(so3.exp), jax.jit(so3.log)
_log_exp = lambda v: so3.log(so3.exp(v))  # noqa: E731
jac_fwd, jac_rev = jax.jit(jax.jacfwd(_log_exp)), jax.jit(jax.jacrev(_log_exp))
SPACE = Poses(length=0.1)
retract, minus = jax.jit(SPACE.retract), jax.jit(SPACE.minus)

unit = st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.asarray).filter(lambda a: np.linalg.norm(a) > 1e-3).map(
    lambda a: a / np.linalg.norm(a))
# Angles anywhere in [0, pi), and within 10^-k of pi and of 0, where the closed forms lose digits.
angle = st.one_of(st.floats(0.0, np.pi, exclude_max=True),
                  st.integers(1, 15).map(lambda k: np.pi - 10.0 ** -k),
                  st.integers(1, 15).map(lambda k: 10.0 ** -k))
rotvec = st.tuples(unit, angle).map(lambda p: p[0] * p[1])
quaternion = st.tuples(*[st.floats(-1.0, 1.0)] * 4).map(np.asarray).filter(lambda v: np.linalg.norm(v) > 1e-3)


@SETTINGS
@given(rotvec)
def test_log_inverts_exp_up_to_pi(w):
    got = np.asarray(log(exp(jnp.asarray(w))))
    np.testing.assert_allclose(got, w, rtol=0, atol=1e-13)


@SETTINGS
@given(quaternion)
def test_exp_inverts_log_on_every_rotation(xyzw):
    R = Rotation.from_quat(xyzw).as_matrix()
    w = np.asarray(log(jnp.asarray(R)))
    assert np.linalg.norm(w) <= np.pi + 1e-12
    np.testing.assert_allclose(np.asarray(exp(jnp.asarray(w))), R, rtol=0, atol=1e-13)
    if np.linalg.norm(w) < np.pi - 1e-6:  # away from pi the answer is unique: SciPy's
        np.testing.assert_allclose(w, Rotation.from_matrix(R).as_rotvec(), rtol=0, atol=1e-12)


def test_log_at_pi_is_a_rotation_by_pi():
    for a in np.eye(3).tolist() + [[1.0, 1.0, 0.0], [1.0, -2.0, 3.0]]:
        a = np.asarray(a) / np.linalg.norm(a)
        R = Rotation.from_rotvec(np.pi * a).as_matrix()
        w = np.asarray(log(jnp.asarray(R)))
        assert abs(np.linalg.norm(w) - np.pi) < 1e-14 and abs(abs(w @ a) - np.pi) < 1e-14


@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(rotvec)
def test_log_exp_derivative_is_the_identity(w):
    """``d log(exp(w)) / dw = I`` in both modes of differentiation, also where a branch switches."""
    if np.linalg.norm(w) > np.pi - 1e-6:  # the derivative blows up only at pi itself (two answers there)
        w = w * (np.pi - 1e-6) / np.linalg.norm(w)
    for J in (jac_fwd(jnp.asarray(w)), jac_rev(jnp.asarray(w))):
        np.testing.assert_allclose(np.asarray(J), np.eye(3), rtol=0, atol=1e-7)


@SETTINGS
@given(st.tuples(*[st.floats(-1.0, 1.0)] * 3).map(np.asarray), quaternion,
       st.tuples(*[st.floats(-0.5, 0.5)] * 3).map(np.asarray), rotvec)
def test_pose_space_minus_inverts_retract(p, xyzw, dp, w):
    space = SPACE
    z = jnp.asarray(np.concatenate([p, Rotation.from_quat(xyzw).as_matrix().reshape(9)]))
    v = jnp.asarray(np.concatenate([dp, space.length * w]))
    z1 = retract(z, v)
    np.testing.assert_allclose(np.asarray(minus(z1, z)), np.asarray(v), rtol=0, atol=1e-13)
    R1 = np.asarray(z1[3:]).reshape(3, 3)
    np.testing.assert_allclose(R1 @ R1.T, np.eye(3), rtol=0, atol=1e-13)
    # and back: retracting the difference lands on the point
    np.testing.assert_allclose(np.asarray(retract(z, minus(z1, z))), np.asarray(z1), rtol=0, atol=1e-13)
