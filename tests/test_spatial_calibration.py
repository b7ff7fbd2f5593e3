"""Position calibration of spatial arms: 6-axis calibration, sensor frames, damped least-squares IK,
outlier flags, and the two spatial benchmarks end to end in tiny configurations."""

from __future__ import annotations

import dataclasses
import importlib
import json
from pathlib import Path

import jax
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import diffeocal  # noqa: F401  (float64)
from diffeocal.calibrators import ParametricThenDiffeo, ParametricThenDiffeoLinear, RigidFrames
from diffeocal.calibrators.frames import align_frames
from diffeocal.calibrators.ik import dls_ik, nominal_ik
from diffeocal.calibrators.outliers import check_measurements
from diffeocal.datasets import spatial_benchmark
from diffeocal.robots import DHChain, load_robot
from diffeocal.robots.simulated import ElastoGeometricArm
from diffeocal.core.errors import error_norms

ROOT = Path(__file__).resolve().parents[1]
TIAGO = ROOT.parent / "shared" / "data" / "tiago"
# One size for every 6-axis fit below and in the tiny benchmark run: compiled code is shared by shape.
N, N_TEST, N_IK = 40, 100, 10


def _benchmark_module(name):
    return importlib.import_module(f"benchmarks.{name}")  # the repository root is on pytest's pythonpath


def _fk(robot, q):
    return np.asarray(jax.vmap(robot.fk)(q))


@pytest.fixture(scope="module")
def ur5e():
    return load_robot("ur5e")


@pytest.fixture(scope="module")
def bench():
    return spatial_benchmark(N, n_test=N_TEST)


@pytest.fixture(scope="module")
def hybrid(ur5e, bench):
    """Parametric stage, then the nonlinear geodesic fit with leave-one-out hyperparameters: 6 joints, 3-D."""
    return ParametricThenDiffeo(ur5e, auto=True).fit(bench.x_train, bench.y_train)


# The accuracy study of the nonlinear 6-axis hybrid with leave-one-out kernels (and IK on it): slow tier; every
# method's calibrate/ik on a 6-axis arm runs in the fast tier's tests/test_cli_matrix_spatial.py.
@pytest.mark.slow
def test_six_axis_calibration_improves_held_out_error(ur5e, bench, hybrid):
    nominal = error_norms(_fk(ur5e, bench.x_test), bench.y_test).mean()
    parametric = error_norms(hybrid.parametric_.predict(bench.x_test), bench.y_test).mean()
    calibrated = error_norms(hybrid.predict(bench.x_test), bench.y_test).mean()
    assert hybrid.second_.report_.converged, hybrid.second_.report_.message
    assert calibrated < nominal / 10, (nominal, calibrated)
    assert calibrated < 0.8 * parametric, (parametric, calibrated)  # the diffeomorphic stage adds to the geometry


@pytest.mark.slow
def test_dls_ik_round_trip_on_a_spatial_model(hybrid, bench):
    y = bench.y_test[:N_IK]
    q, ok = hybrid.ik(y)  # chi^-1(IK0(psi^-1(y))) with a numerical IK0, then DLS on k1
    assert ok.all()
    np.testing.assert_allclose(hybrid.predict(q), y, rtol=0, atol=1e-8)
    q2, ok2 = hybrid.ik(y, q0=bench.x_test[:N_IK])  # any start near a solution
    assert ok2.all() and np.abs(hybrid.predict(q2) - y).max() < 1e-8


def test_dls_ik_reports_unreachable_targets(ur5e):
    far = np.array([[3.0, 0.0, 0.5]])  # beyond the UR5e's reach (about 1 m)
    res = nominal_ik(ur5e, far, max_iter=30)
    assert not res.converged[0] and res.error[0] > 1.5
    with pytest.raises(ValueError, match="starting configurations"):
        dls_ik(lambda q: q, lambda q: q, np.zeros((2, 3)), np.zeros((3, 3)))


def test_sensor_frame_stage_recovers_a_known_transform(ur5e):
    """Noise-free data in a tracker frame turned 150 degrees from the base, marker off the flange."""
    S = np.eye(4)
    S[:3, :3] = Rotation.from_rotvec([0.3, -2.5, 1.0]).as_matrix()
    S[:3, 3] = [1.2, -0.4, 2.0]
    marker = np.array([0.03, -0.07, 0.12])
    true = dataclasses.replace(ur5e, base=S @ np.asarray(ur5e.base), tool=marker)
    q = np.random.default_rng(7).uniform(-np.pi, np.pi, (25, 6))
    y = _fk(true, q)
    S0, t0, rms = align_frames(ur5e, q, y)  # closed form alone is already exact
    assert np.abs(S0 - S).max() < 1e-10 and np.abs(t0 - marker).max() < 1e-10 and rms < 1e-12
    est = RigidFrames(ur5e).fit(q, y)
    np.testing.assert_allclose(est.sensor_from_base_, S, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.tool_, marker, rtol=0, atol=1e-12)
    np.testing.assert_allclose(est.predict(q), y, rtol=0, atol=1e-12)
    in_base = _fk(dataclasses.replace(ur5e, tool=marker), q)
    np.testing.assert_allclose(est.predict_in(q, "base"), in_base, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="frame"):
        est.predict_in(q, "world")
    with pytest.raises(ValueError, match="identifies only"):
        RigidFrames(ur5e, ["base", "a"])


def test_zero_sample_weight_is_leaving_the_measurement_out(ur5e):
    """Cross-validation refits the parametric stage with the held-out fold's weights zero (one compiled
    shape): the same identified model, frames and outlier indices as a fit without those rows."""
    from diffeocal.calibrators import ParametricCalibrator

    real = ElastoGeometricArm(seed=2)
    q = real.sample(N, seed=3)
    y = real(q)
    y[5] += [0.01, 0.0, 0.0]  # a gross error among the kept rows, reported under its own index
    keep = np.ones(N, bool)
    keep[[0, 7, 8, 20, 33]] = False
    a = ParametricCalibrator(ur5e).fit(q, y, sample_weight=keep.astype(float))
    b = ParametricCalibrator(ur5e).fit(q[keep], y[keep])
    q_new = real.sample(50, seed=4)  # the identifiable part: predictions (redundant parameters may differ)
    np.testing.assert_allclose(a.predict(q_new), b.predict(q_new), rtol=0, atol=1e-9)
    # Started from the fit on all the data (as cross-validation does): at least as good a least-squares fit
    # of the fold (here LM from the frame alignment stops at its evaluation limit and the warm start
    # converges), the same model up to its weakly identified directions (well below its own error).
    full = ParametricCalibrator(ur5e).fit(q, y)
    c = ParametricCalibrator(ur5e).fit(q, y, sample_weight=keep.astype(float), init=full.delta_)
    assert c.report_["residual_sigma"] <= b.report_["residual_sigma"] * (1 + 1e-9)
    assert np.abs(c.predict(q_new) - b.predict(q_new)).max() < 1e-4
    with pytest.raises(ValueError, match="init must be"):
        ParametricCalibrator(ur5e).fit(q, y, init=full.delta_[:-1])
    assert a.report_["residual_sigma"] == pytest.approx(b.report_["residual_sigma"], rel=1e-8)
    assert 5 in a.report_["outliers"]["outliers"]
    assert a.report_["outliers"]["outliers"] == [int(np.flatnonzero(keep)[i]) for i in b.report_["outliers"]["outliers"]]
    Sa, ta, rms_a = align_frames(ur5e, q, y, weights=keep.astype(float))
    Sb, tb, rms_b = align_frames(ur5e, q[keep], y[keep])
    np.testing.assert_allclose(Sa, Sb, rtol=0, atol=1e-10)
    np.testing.assert_allclose(ta, tb, rtol=0, atol=1e-10)
    assert rms_a == pytest.approx(rms_b, rel=1e-8)
    for bad in (np.ones(N - 1), -keep.astype(float), np.full(N, np.nan)):
        with pytest.raises(ValueError, match="sample_weight"):
            ParametricCalibrator(ur5e).fit(q, y, sample_weight=bad)


def test_prismatic_joint_in_a_sensor_frame():
    """An RPR arm (vertical lift between two revolute joints) seen from an unknown tracker frame, with a
    joint-1 gear error and a wobble of joint 3 along the lift's travel (joint-space errors, chi's job):
    rigid frames + diffeo-linear, with the lift's kernel width in metres chosen from the data."""
    robot = DHChain(a=[0.0, 0.0, 0.4], alpha=[0.0, np.pi / 2, 0.0], d=[0.3, 0.0, 0.0], theta=[0.0, 0.0, 0.0],
                    revolute=(True, False, True), tool=[0.0, 0.0, 0.05])
    S = np.eye(4)
    S[:3, :3] = Rotation.from_rotvec([0.02, -0.01, 1.2]).as_matrix()
    S[:3, 3] = [0.1, 0.2, -0.3]
    true = dataclasses.replace(robot, base=S, tool=np.array([0.01, 0.02, 0.08]))

    def real(q):
        dq = np.zeros_like(q)
        dq[:, 0] = 2e-3 * np.sin(q[:, 0] + 0.3)
        dq[:, 2] = 3e-3 * np.sin(10 * q[:, 1])
        return _fk(true, q + dq)

    rng = np.random.default_rng(3)
    lo, hi = np.array([-np.pi, 0.0, -np.pi]), np.array([np.pi, 0.5, np.pi])
    q, q_test = rng.uniform(lo, hi, (40, 3)), rng.uniform(lo, hi, (200, 3))
    est = ParametricThenDiffeoLinear(robot, ["base", "tool"], auto=True).fit(q, real(q))
    rigid = error_norms(est.parametric_.predict(q_test), real(q_test)).mean()
    calibrated = error_norms(est.predict(q_test), real(q_test)).mean()
    assert calibrated < rigid / 5, (rigid, calibrated)
    assert np.abs(est.sensor_from_base_ - S).max() < 2e-3  # the frame, up to what the joint errors move
    lift = est.second_.hyperparameters["joint_width"][1]
    assert 1e-3 < lift < 1.0  # m^2: a length scale between 2 cm and 70 cm on a 50 cm travel


def test_outlier_flag_catches_a_stale_joint_row(ur5e):
    real = ElastoGeometricArm(seed=1)
    rng = np.random.default_rng(11)
    q = real.sample(30, seed=5)
    q_stale = q.copy()
    # Row 12 was measured after the arm moved on, but its joint reading is row 11's: a near-duplicate
    # configuration whose measured position is centimetres away.
    q_moved = q[11] + np.array([0.0, 0.04, -0.03, 0.02, 0.0, 0.0])
    q_stale[12] = q[11] + 1e-4 * rng.standard_normal(6)
    y = real(q)
    y[12] = real(q_moved[None])[0]
    y += 20e-6 * rng.standard_normal(y.shape)
    rep = check_measurements(ur5e, q_stale, y)
    assert rep["suspects"] == [12], rep["suspects"]
    assert [p["rows"] for p in rep["repeats"]] == [(11, 12)]
    clean = check_measurements(ur5e, q, real(q))
    assert clean["suspects"] == [] and clean["repeats"] == []


def test_check_refits_without_the_flagged_and_uses_its_alpha(ur5e):
    """A 3 mm error among 80 geometric-only measurements with 20 um noise: the least-squares fit it pulled
    flagged two good rows beside it ('0.34 mm > 0.34 mm'); left out and refitted, it stands alone. A larger
    alpha (more false alarms allowed) lowers the threshold: --alpha had no effect."""
    from dataclasses import replace

    real = replace(ElastoGeometricArm(seed=0), sag=0.0, gear_deg=(0.0, 0.0))
    rng = np.random.default_rng(2)
    q = real.sample(80, seed=3)
    y = real(q) + 20e-6 * rng.standard_normal((80, 3))
    y[9, 0] += 3e-3
    rep = check_measurements(ur5e, q, y, params=["default"])
    assert rep["suspects"] == [9], rep["suspects"]
    assert len(rep["loo_error"]) == 80 and abs(rep["loo_error"][9] - 3e-3) < 2e-4  # its prediction from the others
    assert rep["threshold"] < 2e-4
    loose = check_measurements(ur5e, q, y, params=["default"], alpha=0.5)
    assert loose["threshold"] < rep["threshold"]


def test_repeats_are_the_brute_force_pairs_and_scale_to_1e5_postures():
    """inconsistent_repeats' k-d tree against every pair (max-norm distance at most q_tol, positions further
    apart than the threshold, in row order), and 1e5 postures of 6 joints without an N x N table."""
    from diffeocal.calibrators.outliers import inconsistent_repeats

    rng = np.random.default_rng(3)
    q = rng.uniform(-1, 1, (300, 3))
    q[50:60] = q[:10] + rng.uniform(-1.2e-3, 1.2e-3, (10, 3))  # some within q_tol = 1e-3, some not
    q[70] = q[5]
    y = rng.uniform(-0.01, 0.01, (300, 3))
    got = inconsistent_repeats(q, y, threshold=1e-3)
    dq = np.max(np.abs(q[:, None] - q[None]), axis=2)
    i, j = np.nonzero(np.triu(dq <= 1e-3, k=1))
    want = [(a, b) for a, b in zip(i, j) if np.linalg.norm(y[a] - y[b]) > 1e-3]
    assert [p["rows"] for p in got] == want and len(want) >= 3
    np.testing.assert_allclose([p["dq"] for p in got], [dq[a, b] for a, b in want])
    big = rng.uniform(-3, 3, (10**5, 6))
    big[-1] = big[0]
    out = inconsistent_repeats(big, np.vstack([np.zeros((10**5 - 1, 3)), np.ones(3)]), threshold=0.1)
    assert [p["rows"] for p in out] == [(0, 10**5 - 1)]


@pytest.mark.slow  # a benchmark, end to end: the slow tier
def test_spatial_benchmark_runs_end_to_end(tmp_path):
    mod = _benchmark_module("spatial_6axis")
    assert mod.main(["--out", str(tmp_path), "--sizes", str(N), "--n-test", str(N_TEST), "--n-ik", str(N_IK),
                     "--methods", "nominal,parametric+diffeo-linear"]) == 0
    res = json.loads((tmp_path / "spatial_6axis.json").read_text())
    methods = res["curve"][str(N)]["methods"]
    assert set(methods) == {"nominal", "parametric+diffeo-linear"}
    assert res["stamp"]["machine"] and res["stamp"]["command"].startswith("python -m benchmarks.spatial_6axis")
    assert (tmp_path / "spatial_6axis_learning_curve.png").stat().st_size > 0
    # the user's number: calibrated IK reaches the targets far better than the nominal IK
    assert methods["nominal"]["ik"]["reached"]["mean"] == pytest.approx(res["ik_before"]["mean"])
    assert methods["parametric+diffeo-linear"]["ik"]["reached"]["mean"] < res["ik_before"]["mean"] / 5


@pytest.mark.skipif(not TIAGO.is_dir(), reason="the TIAGo data set is not next to the repository")
def test_tiago_benchmark_runs_end_to_end(tmp_path):
    mod = _benchmark_module("tiago")
    assert mod.main(["--out", str(tmp_path), "--methods", "rigid", "--folds", "2"]) == 0
    res = json.loads((tmp_path / "tiago.json").read_text())
    assert res["flagged_bad_row"] and res["data_check"]["suspects"] == [9]
    assert res["n_postures"] == 34
    assert 2e-3 < res["methods"]["rigid"]["test"]["mean"] < 8e-3
    assert (tmp_path / "tiago.png").stat().st_size > 0
