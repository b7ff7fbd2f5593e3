"""Full-pose calibration: SO(3) maps, Lie-group geodesics on SE(3), pose fits, IK and model files."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from diffeocal.calibrators import DiffeoCalibrator, ParametricCalibrator, ParametricThenDiffeo, load_model
from diffeocal.core import poseflow, so3
from diffeocal.core.kernels import GaussianKernel
from diffeocal.core.shooting import RK2, RK4
from diffeocal.core.taskspace import Poses
from diffeocal.robots.catalog import ur5e
from diffeocal.core.so3 import np_pose_errors, np_transform_to_pose, skew
from diffeocal.robots.simulated import ElastoGeometricArm

SPACE, KERNEL = Poses(0.2), GaussianKernel(0.5)


def _landmarks(n=5, seed=0, scale=0.3):
    rng = np.random.default_rng(seed)
    z0 = poseflow.join(jnp.asarray(0.3 * rng.normal(size=(n, 3))), so3.exp(jnp.asarray(rng.normal(size=(n, 3)))))
    return z0, jnp.asarray(scale * rng.normal(size=(n, 6)))


def test_so3_exp_log_round_trip_and_small_angles():
    rng = np.random.default_rng(1)
    w = np.concatenate([rng.normal(size=(20, 3)), 1e-9 * rng.normal(size=(3, 3)), np.zeros((1, 3))])
    R = np.asarray(so3.exp(jnp.asarray(w)))
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=1e-14)
    ok = np.linalg.norm(w, axis=1) < np.pi
    np.testing.assert_allclose(np.asarray(so3.log(jnp.asarray(R)))[ok], w[ok], atol=1e-12)
    # derivatives exist and are right at the identity: d exp(t w)/dt at 0 = [w]
    d = jax.jacfwd(lambda t: so3.exp(t * jnp.asarray(w[0])))(0.0)
    np.testing.assert_allclose(d, np.asarray(skew(jnp.asarray(w[0]))), atol=1e-14)
    g = jax.grad(lambda v: jnp.sum(so3.log(so3.exp(v)) ** 2))(jnp.zeros(3))
    assert np.all(np.isfinite(g))


def test_pose_geodesic_stays_on_the_group_and_conserves_energy():
    z0, mu = _landmarks()
    drift = []
    for T in (5, 10, 20):
        g = SPACE.shoot(KERNEL, z0, mu, RK4, T)
        _, R = poseflow.split(jnp.concatenate([g.z.reshape(-1, 12), g.z1]))
        assert float(jnp.max(jnp.abs(R @ jnp.swapaxes(R, -1, -2) - jnp.eye(3)))) < 1e-12
        assert float(jnp.max(jnp.abs(jnp.linalg.det(R) - 1.0))) < 1e-12
        drift.append(abs(float(SPACE.hamiltonian(KERNEL, g.z1, g.r1) - SPACE.hamiltonian(KERNEL, z0, mu))))
    # RK4 in the Lie algebra: the energy error falls at 4th order
    assert drift[0] / drift[1] > 10 and drift[1] / drift[2] > 10


def test_pose_hamilton_equations_match_canonical_coordinates():
    """The right-trivialized equations (poseflow) against Hamilton's equations in exponential
    coordinates R = exp([phi]) R0, integrated as a plain ODE: they must give the same motion."""
    z0, mu = _landmarks(n=4, seed=2)
    p0, R0 = poseflow.split(z0)
    L = SPACE.length

    def dexp_inv_t(phi):  # (dexp_phi^-1)^T, exact
        t = jnp.linalg.norm(phi)
        K = skew(phi)
        return (jnp.eye(3) - 0.5 * K + (1 - (t / 2) / jnp.tan(t / 2)) / t**2 * K @ K).T

    def H(qc, pi):
        p, phi = qc[:, :3], qc[:, 3:]
        z = poseflow.join(p, jax.vmap(so3.exp)(phi) @ R0)
        m = jnp.einsum("iab,ib->ia", jax.vmap(dexp_inv_t)(phi), pi[:, 3:])
        mu_ = jnp.concatenate([pi[:, :3], m / L], axis=1)
        return 0.5 * jnp.sum(mu_ * (SPACE.gram(KERNEL, z, z) @ mu_))

    def rhs(y, _):
        dq, dpi = jax.grad(H, argnums=(1, 0))(*y)
        return dq, -dpi

    phi0 = 1e-9 * jnp.ones((4, 3))  # exponential coordinates are singular-free only off phi = 0
    y = (jnp.concatenate([p0, phi0], 1), jnp.concatenate([mu[:, :3], L * mu[:, 3:]], 1))
    steps, h = 100, 0.5 / 100

    def rk4(y, _):
        k1 = rhs(y, 0)
        k2 = rhs(jax.tree.map(lambda a, b: a + h / 2 * b, y, k1), 0)
        k3 = rhs(jax.tree.map(lambda a, b: a + h / 2 * b, y, k2), 0)
        k4 = rhs(jax.tree.map(lambda a, b: a + h * b, y, k3), 0)
        return jax.tree.map(lambda a, b1, b2, b3, b4: a + h / 6 * (b1 + 2 * b2 + 2 * b3 + b4), y, k1, k2, k3, k4), None

    (q1, _), _ = jax.lax.scan(rk4, y, None, length=steps)
    g = SPACE.shoot(KERNEL, poseflow.join(p0, jax.vmap(so3.exp)(phi0) @ R0), 0.5 * mu, RK4, steps)  # H quadratic in mu
    p1, R1 = poseflow.split(g.z1)
    np.testing.assert_allclose(p1, q1[:, :3], atol=1e-9)
    np.testing.assert_allclose(R1, jax.vmap(so3.exp)(q1[:, 3:]) @ R0, atol=1e-8)


def test_pose_flow_identity_inverse_and_landmarks():
    z0, mu = _landmarks(scale=0.1)
    zero = SPACE.shoot(KERNEL, z0, jnp.zeros_like(mu), RK2, 5)
    pts, _ = _landmarks(n=7, seed=3)
    assert float(jnp.max(jnp.abs(SPACE.flow(KERNEL, zero, pts, RK2) - pts))) == 0.0
    errs = []
    for T in (5, 10, 20):
        g = SPACE.shoot(KERNEL, z0, mu, RK4, T)
        np.testing.assert_allclose(SPACE.flow(KERNEL, g, z0, RK4), g.z1, atol=1e-14)  # passive = landmark
        back = SPACE.flow(KERNEL, SPACE.reverse(KERNEL, g, RK4), SPACE.flow(KERNEL, g, pts, RK4), RK4)
        errs.append(float(jnp.max(jnp.abs(back - pts))))
    assert errs[-1] < 1e-8 and errs[0] / errs[1] > 12  # 4th order: 16x per halving


@pytest.fixture(scope="module")
def arm_data():
    """Poses of the simulated 6-axis arm (DH errors, offsets, compliance, gear errors), noise-free."""
    real = ElastoGeometricArm(seed=0)
    rng = np.random.default_rng(5)
    q = rng.uniform(real.lower, real.upper, size=(300, 6))
    return real, q[:60], np_transform_to_pose(real(q[:60], poses=True)), q[60:], np_transform_to_pose(real(q[60:], poses=True))


def test_scalar_last_quaternions_under_scalar_first_headers_are_refused(arm_data, tmp_path):
    """xyzw values under qw,qx,qy,qz headers have unit norm: only the kinematics tells. The real arm's poses, a
    sensor turned 40 degrees and a turned marker frame: as given they fit the nominal to a few degrees (constant
    turns fitted), swapped they do not, and the command line names the --columns that reads them right."""
    from cli_matrix import invoke
    from diffeocal.calibrators.frames import orientation_residual_deg, scalar_last_evidence
    from diffeocal.io.data import write_measurements

    real, q, y, _, _ = arm_data
    robot = ur5e()
    A = Rotation.from_rotvec([0.3, -0.5, 0.4])
    B = Rotation.from_rotvec([1.2, 0.0, 0.3])
    turned = (A * Rotation.from_quat(y[:, 3:], scalar_first=True) * B).as_quat(scalar_first=True)
    assert np.median(orientation_residual_deg(robot, q, turned)) < 1.0  # the arm's own errors
    exact = (A * Rotation.from_matrix(np.asarray(jax.vmap(robot.transform)(jnp.asarray(q)))[:, :3, :3]) * B)
    assert orientation_residual_deg(robot, q, exact.as_quat(scalar_first=True)).max() < 1e-6
    assert scalar_last_evidence(robot, q, turned) is None
    xyzw = turned[:, [1, 2, 3, 0]]
    assert "look scalar-last" in scalar_last_evidence(robot, q, xyzw)
    write_measurements(tmp_path / "p.csv", q, np.concatenate([y[:, :3], xyzw], axis=1))
    r = invoke("calibrate", "--robot", "ur5e", "--data", tmp_path / "p.csv", "--method", "rigid", "--out",
               tmp_path / "m.dcal")
    assert r.exit_code == 2 and "--columns 'quat=qz,qw,qx,qy'" in " ".join(r.output.split()), r.output
    r = invoke("calibrate", "--robot", "ur5e", "--data", tmp_path / "p.csv", "--method", "rigid", "--out",
               tmp_path / "m.dcal", "--columns", "quat=qz,qw,qx,qy")
    assert r.exit_code == 0, r.output


def test_pure_base_frame_error_is_recovered_exactly():
    robot = ur5e()
    rng = np.random.default_rng(4)
    q, qt = rng.uniform(-2, 2, size=(30, 6)), rng.uniform(-2, 2, size=(50, 6))
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = Rotation.from_rotvec([0.01, -0.02, 0.015]).as_matrix(), [0.002, -0.001, 0.003]
    poses = lambda q: np_transform_to_pose(E @ np.asarray(jax.vmap(robot.transform)(jnp.asarray(q))))  # noqa: E731
    cal = ParametricThenDiffeo(robot, ["base"], task="pose", joint_width=1.0, task_width=1.0, gamma=1.0,
                               sigma=1e-4).fit(q, poses(q))
    dp, dr = np_pose_errors(cal.predict(qt), poses(qt))
    assert dp.max() < 1e-10 and dr.max() < 1e-10
    np.testing.assert_allclose(cal.sensor_from_base_, E, atol=1e-12)


@pytest.mark.parametrize("kind", ["dh", "urdf"])
def test_tool_orientation_is_identified_from_poses(kind, tmp_path):
    """A marker frame turned 70 degrees on the flange, a sensor frame and a tool point, noise-free poses: the
    closed-form start alone reproduces the poses (for URDF, with the tool point turned into the new tip frame),
    the rigid and the parametric pose fits recover the turn (DH ``tool_rpy``, URDF ``tip_rpy``); positions
    alone leave it out of the default selection, and it survives a model file."""
    import dataclasses

    from diffeocal.calibrators.frames import frame_initial_guess
    from diffeocal.calibrators.parametric import _model, small_motion
    from diffeocal.calibrators.rigid import RigidFrames
    from diffeocal.robots.urdf import URDFChain, write_urdf

    # URDF: the tool point after the tip frame, so that turning tip_rpy turns it too
    dh = ur5e(tool=(0.01, -0.02, 0.05) if kind == "dh" else None)
    robot = dh if kind == "dh" else URDFChain.from_urdf(write_urdf(dh, tmp_path / "arm.urdf"), tool=(0.03, 0.04, 0.1))
    field, labels = ("tool_rpy", ("tool.roll", "tool.pitch", "tool.yaw")) if kind == "dh" else (
        "tip_rpy", ("tip.roll", "tip.pitch", "tip.yaw"))
    turn = np.asarray(getattr(robot, field)) + np.array([0.3, -0.2, 1.2])
    real = dataclasses.replace(robot, **{field: jnp.asarray(turn)},
                               base=small_motion(jnp.array([0.5, -0.2, 0.1, 0.2, -0.1, 2.0])) @ robot.base)
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, size=(30, 6))
    y = np_transform_to_pose(np.asarray(jax.vmap(real.transform)(jnp.asarray(q))))
    rig = RigidFrames(robot, task="pose")
    start = frame_initial_guess(robot, rig.parameterization.labels, rig.parameterization.nominal, q, y[:, :3],
                                orientations=rig._to_points(y)[:, 3:].reshape(-1, 3, 3))
    guess = _model(rig.parameterization.structure, robot, jnp.asarray(start))
    dp, dr = np_pose_errors(np_transform_to_pose(np.asarray(jax.vmap(guess.transform)(jnp.asarray(q)))), y)
    assert dp.max() < 1e-9 and dr.max() < 1e-9
    for est in (rig, ParametricCalibrator(robot, task="pose")):
        est.fit(q, y)
        assert set(labels) <= set(est.selected)
        np.testing.assert_allclose([est.params_[lab] for lab in labels], turn, atol=1e-9)
        dp, dr = np_pose_errors(est.predict(q), y)
        assert dp.max() < 1e-10 and dr.max() < 1e-10
    est.save(tmp_path / "p.dcal")
    back = load_model(tmp_path / "p.dcal")
    np.testing.assert_allclose(np.asarray(getattr(back.robot_, field)), turn, atol=1e-9)
    # A file from before the turn was a parameter (its 3 entries missing) loads with the turn at its nominal.
    with np.load(tmp_path / "p.dcal", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["delta"], arrays["std"] = arrays["delta"][:-3], arrays["std"][:-3]
    with open(tmp_path / "old.dcal", "wb") as f:
        np.savez(f, **arrays)
    old = load_model(tmp_path / "old.dcal")
    np.testing.assert_array_equal(np.asarray(getattr(old.robot_, field)), np.asarray(getattr(robot, field)))
    np.testing.assert_allclose(np.delete(old.delta_, -np.arange(1, 4)), np.delete(est.delta_, -np.arange(1, 4)))
    pos = ParametricCalibrator(robot).fit(q, y[:, :3])
    assert not set(labels) & set(pos.selected)


# The geodesic variant is the slow tier's (56 s on the 2-core machine); the default flow runs by default.
# An accuracy study (60 poses, the nonlinear flow): slow tier. The fast tier fits pose flows through every
# command in tests/test_cli_matrix_spatial.py.
@pytest.mark.slow
@pytest.mark.parametrize("flow", ["geodesic", "stationary"])
def test_pose_fit_reduces_position_and_orientation_errors(arm_data, tmp_path, flow):
    real, q, y, qt, yt = arm_data
    robot = ur5e()
    # hyperparameters as leave-one-out selects them on these data (auto=True), fixed to keep the test fast
    cal = ParametricThenDiffeo(robot, task="pose", joint_width=[0.2, 0.5, 0.25, 0.2, 0.2, 0.2], task_width=0.9,
                               gamma=70.0, sigma=0.5, flow=flow).fit(q, y)
    assert cal.second_.report_.converged
    nom_p, nom_r = np_pose_errors(np_transform_to_pose(np.asarray(jax.vmap(robot.transform)(jnp.asarray(qt)))), yt)
    par_p, par_r = np_pose_errors(cal.parametric_.predict(qt), yt)  # the first stage: the parametric baseline
    cal_p, cal_r = np_pose_errors(cal.predict(qt), yt)
    assert par_r.mean() < nom_r.mean()
    assert cal_p.mean() < 0.6 * par_p.mean() and cal_r.mean() < 0.6 * par_r.mean()
    # the reports' training errors are the positions' (as export prints them), not mixed with the rotation
    for stage, rms in ((cal.parametric_, cal.parametric_.report_["train_rms"]), (cal.second_, cal.second_.report_.train_rms)):
        np.testing.assert_allclose(rms, np.sqrt(np.mean(np_pose_errors(stage.predict(q), y)[0] ** 2)), rtol=1e-6)
    # the values stay rigid motions, the Jacobian is the autodiff one of the pose map, files round-trip
    pts = cal.second_.model_(jnp.asarray(qt[:5]))
    R = pts[:, 3:].reshape(-1, 3, 3)
    assert float(jnp.max(jnp.abs(R @ jnp.swapaxes(R, -1, -2) - jnp.eye(3)))) < 1e-12
    J = cal.jacobian(qt[:3])
    eps = 1e-6
    for k in range(6):
        dq = np.zeros(6)
        dq[k] = eps
        a, b = cal.predict(qt[:3] + dq), cal.predict(qt[:3] - dq)
        np.testing.assert_allclose((a[:, :3] - b[:, :3]) / (2 * eps), J[:, :3, k], atol=1e-7)
        w = (Rotation.from_quat(a[:, 3:], scalar_first=True) * Rotation.from_quat(b[:, 3:], scalar_first=True).inv())
        np.testing.assert_allclose(w.as_rotvec() / (2 * eps), J[:, 3:, k], atol=1e-7)
    det = np.linalg.det(cal.second_.jacobian_psi(yt[:20]))
    assert det.min() > 0
    cal.save(tmp_path / "pose.dcal")
    back = load_model(tmp_path / "pose.dcal")
    np.testing.assert_array_equal(back.predict(qt[:10]), cal.predict(qt[:10]))


def test_pose_ik_round_trip(arm_data):
    real, q, y, qt, yt = arm_data
    cal = DiffeoCalibrator(ur5e(), task="pose", joint_width=1.0, task_width=0.5, gamma=1.0, sigma=1e-6).fit(q, y)
    target = cal.predict(qt[:6] + 0.05)
    sol, ok = cal.ik(target)
    dp, dr = np_pose_errors(cal.predict(sol), target)
    assert ok.all() and dp.max() < 1e-8 and dr.max() < 1e-8


def test_pose_input_errors():
    robot = ur5e()
    with pytest.raises(ValueError, match="shape"):
        DiffeoCalibrator(robot, task="pose").fit(np.zeros((10, 6)), np.zeros((10, 3)))
    q = np.random.default_rng(0).uniform(-1, 1, size=(10, 6))
    y = np.tile([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0], (10, 1))
    y[4, 3] = 2.0
    with pytest.raises(ValueError, match="row 4"):
        DiffeoCalibrator(robot, task="pose").fit(q, y)
    with pytest.raises(ValueError, match="task"):
        DiffeoCalibrator(robot, task="orientation")
    from diffeocal.robots import load_robot

    with pytest.raises(ValueError, match="full-pose"):
        DiffeoCalibrator(load_robot("planar-rr"), task="pose")


def test_generalized_parametric_stage_on_poses(arm_data):
    """GLS under the diffeo stage's covariance works in the 6-D tangent coordinates of poses: the re-identified
    stage lowers ``r^T C^-1 r`` below the least-squares stage's, and its check is recorded."""
    from scipy.linalg import solve_triangular

    from diffeocal.calibrators import DiffeoLinearCalibrator, ParametricCalibrator
    from diffeocal.calibrators.hybrid import generalized
    from diffeocal.calibrators.linear import linear_loo

    _, q, y, _, _ = arm_data
    par = ParametricCalibrator(ur5e(), task="pose").fit(q, y)
    lin = DiffeoLinearCalibrator(par.robot_, task="pose", joint_width=[0.2, 0.5, 0.25, 0.2, 0.2, 0.2], task_width=0.9,
                                 gamma=70.0, sigma=0.5).fit(q, y)
    gls = generalized(par, lin, q, y)
    check = gls.report_["generalized_check"]
    assert gls is not par and gls.report_["generalized"] and check["kept"]
    L = linear_loo(lin, par.robot_, q, lin._to_points(y))[2]
    space = lin.deformation.task

    def gls_norm(est):
        r = np.asarray(space.minus(jnp.asarray(est._to_points(est.predict(q))), jnp.asarray(lin._to_points(y))))
        return float(np.sum(solve_triangular(L, r.reshape(-1), lower=True) ** 2))

    assert gls_norm(gls) < 0.999 * gls_norm(par)
