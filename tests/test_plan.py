"""Measurement planning (issue 22 item 1): greedy reduction of the integrated posterior variance of the
universal-kriging model (the default), and greedy maximum entropy."""

import numpy as np
import pytest
from typer.testing import CliRunner

import diffeocal
from diffeocal.cli import app
from diffeocal.core.taskspace import task_space
from diffeocal.io.data import read_measurements, write_csv
from diffeocal.planning import _parameter_jacobian, joint_limits, plan
from diffeocal.robots import PlanarChain

ARM = PlanarChain((1.0, 0.5))
POOL = np.random.default_rng(3).uniform(-np.pi, np.pi, size=(600, 2))
runner = CliRunner()


@pytest.fixture(scope="module")
def planned():
    return plan(ARM, 12, candidates=POOL)


def test_plan_picks_distinct_candidates_in_a_prefix_order(planned):
    assert diffeocal.plan is plan
    np.testing.assert_array_equal(planned.q, POOL[planned.index])
    assert len(set(planned.index.tolist())) == 12
    short = plan(ARM, 5, candidates=POOL)
    np.testing.assert_array_equal(short.index, planned.index[:5])  # any prefix is the plan of its length


def test_first_postures_identify_the_parameters(planned):
    """The parametric part dominates the prior: the first 3 postures (6 coordinates) identify the planar arm's
    6 default parameters (lengths, offsets, base x, y), better conditioned than random triples; only then does
    the mean posterior variance fall below the kernel stage's prior."""
    def cond(q):
        J = _parameter_jacobian(ARM, q, task_space("position"), None).reshape(-1, 6)
        return np.linalg.cond(J / np.linalg.norm(J, axis=0))

    rng = np.random.default_rng(1)
    random = np.median([cond(POOL[rng.choice(600, 3, replace=False)]) for _ in range(50)])
    assert cond(planned.q[:3]) < min(random, 1e6)
    # identified at the third posture: the parametric prior (1e4 times the kernel's) is gone
    assert planned.variance[1] > 1e3 and planned.variance[2] < 3
    assert np.all(np.diff(planned.variance[2:]) < 0)


def test_planned_postures_beat_random_ones(planned):
    """Mean posterior variance over the pool after the 12 planned postures against 12 random ones (each
    conditioned as 'existing', plus one planned posture, so 13: the comparison favours random)."""
    rng = np.random.default_rng(0)
    for _ in range(3):
        random = plan(ARM, 1, candidates=POOL, existing=POOL[rng.choice(600, 12, replace=False)])
        assert planned.variance[-1] < 0.95 * random.variance[-1]


def test_existing_postures_are_not_planned_again():
    res = plan(ARM, 6, candidates=POOL, existing=POOL[:40])
    assert not set(res.index.tolist()) & set(range(40))
    with pytest.raises(ValueError, match="cannot plan 700 postures from 600"):
        plan(ARM, 700, candidates=POOL)


def test_repeated_candidates_are_planned_once():
    """A pool with every posture twice (and once a turn away): calibrate refuses repeated configurations."""
    pool = np.concatenate([POOL[:30], POOL[:30], POOL[:30] + np.array([2 * np.pi, 0.0])])
    res = plan(ARM, 20, candidates=pool, existing=POOL[:2])
    assert len({int(i) % 30 for i in res.index}) == 20 and not {int(i) % 30 for i in res.index} & {0, 1}
    with pytest.raises(ValueError, match="only 28 distinct postures"):
        plan(ARM, 29, candidates=pool, existing=POOL[:2])


def test_kernel_stage_alone_and_limits():
    res = plan(ARM, 4, samples=300, parametric=False, limits=[(-1.0, 1.0), (0.0, 2.0)])
    assert not res.parametric and np.all(res.q[:, 0] >= -1) and np.all(res.q[:, 1] <= 2)
    assert np.all(np.diff(res.variance) < 0) and res.variance[0] < 1
    with pytest.raises(ValueError, match="joint 1 has no usable limits"):
        joint_limits(ARM, [(1.0, 0.0), (0.0, 1.0)])
    from diffeocal.robots import DHChain

    slide = DHChain(a=[0.3, 0.0], alpha=[0.0, 0.0], d=[0.0, 0.0], theta=[0.0, 0.0], revolute=(True, False))
    with pytest.raises(ValueError, match=r"joint 2 has no usable limits \(none given\): give limits=\[\(lo, hi\)"):
        joint_limits(slide)
    # a revolute range wider than a turn (a URDF's degrees read as radians): one turn about its middle
    lo, hi = joint_limits(ARM, [(-170.0, 170.0), (1.0, 9.0)])
    np.testing.assert_allclose(lo, [-np.pi, 5.0 - np.pi])
    np.testing.assert_allclose(hi, [np.pi, 5.0 + np.pi])


def test_cli_plan_from_candidates(tmp_path):
    write_csv(tmp_path / "pool.csv", {"shoulder": POOL[:, 0], "elbow": POOL[:, 1]})
    r = runner.invoke(app, ["plan", "--robot", "planar-rr", "--n", "8", "--out", str(tmp_path / "p.csv"),
                            "--candidates", str(tmp_path / "pool.csv"), "--columns", "q=shoulder,elbow"])
    assert r.exit_code == 0, r.output
    assert "planned 8 postures for the parametric stage's parameters and the kernel stage" in r.output
    assert (tmp_path / "p.csv").read_text().splitlines()[0] == "shoulder,elbow"
    got = read_measurements(tmp_path / "p.csv", 2, 2, positions="ignore", columns="q=shoulder,elbow").q
    np.testing.assert_allclose(got, plan(ARM, 8, candidates=POOL).q, rtol=0, atol=1e-12)
    r = runner.invoke(app, ["plan", "--robot", "planar-rr", "--n", "3", "--out", str(tmp_path / "s.csv"),
                            "--samples", "200", "--limits", "-1:1"])
    assert r.exit_code != 0 and "--limits needs lo:hi for each of the 2 joints" in r.output
    # --degrees: the limits too are degrees, as the CSV written
    r = runner.invoke(app, ["plan", "--robot", "planar-rr", "--n", "5", "--out", str(tmp_path / "d.csv"),
                            "--samples", "300", "--limits", "-30:30,60:90", "--degrees"])
    assert r.exit_code == 0, r.output
    q = np.loadtxt(tmp_path / "d.csv", delimiter=",", skiprows=1)
    assert "more postures would identify" not in r.output  # 5 postures identify the planar arm's parameters
    # 3 postures leave some unidentified: the variance above the kernel stage's prior says why
    r = runner.invoke(app, ["plan", "--robot", "ur5e", "--n", "3", "--out", str(tmp_path / "u.csv"),
                            "--samples", "200"])
    assert r.exit_code == 0 and "(more postures would identify every parameter)" in " ".join(r.output.split())
    assert np.all(np.abs(q[:, 0]) <= 30) and np.all((q[:, 1] >= 60) & (q[:, 1] <= 90)) and np.ptp(q[:, 0]) > 10
    # a plan of 50 or more without a prior model suggests the second round (benchmarks/planning.py)
    r = runner.invoke(app, ["plan", "--robot", "planar-rr", "--n", "50", "--out", str(tmp_path / "t.csv"),
                            "--samples", "300"])
    assert r.exit_code == 0 and "measure the first 25, calibrate, and plan the rest with --existing" in " ".join(
        r.output.split()), r.output
    # the same limits without --degrees: radians many turns out, refused naming --degrees; and lo < hi
    for lim, says in (("-1:1,60:90", "joint 2 is revolute and '60:90' reaches 14.3 turns in radians: if these "
                                       "are degrees, add --degrees"),
                      ("-1:1,2:1", "joint 2 needs finite lo < hi, got '2:1'")):
        r = runner.invoke(app, ["plan", "--robot", "planar-rr", "--n", "5", "--out", str(tmp_path / "e.csv"),
                                "--samples", "300", "--limits", lim])
        assert r.exit_code != 0 and says in " ".join(r.output.split()) and not (tmp_path / "e.csv").exists()


def test_both_criteria_plan_alike_on_the_planar_arm_and_arguments_are_checked(planned):
    """Both criteria are greedy: on the planar arm (2 joints, where maximum entropy has no outstretched postures
    to prefer) they end within 10% of each other in mean posterior variance over the pool, by different
    postures; the 6-axis comparison of held-out errors is benchmarks/planning.py's. A reference set of every
    candidate gives the same kind of plan as the default subset of 256."""
    entropy = plan(ARM, 12, candidates=POOL, criterion="entropy")
    assert planned.variance[-1] < 1.1 * entropy.variance[-1] and entropy.variance[-1] < 1.1 * planned.variance[-1]
    assert not np.array_equal(planned.index, entropy.index)
    full = plan(ARM, 12, candidates=POOL, references=len(POOL))
    assert len(set(full.index.tolist())) == 12 and full.variance[2] < 3
    assert full.variance[-1] <= 1.1 * planned.variance[-1]
    with pytest.raises(ValueError, match="criterion must be 'variance' or 'entropy', got 'magic'"):
        plan(ARM, 3, candidates=POOL, criterion="magic")
    with pytest.raises(ValueError, match="references must be a positive integer, got 0"):
        plan(ARM, 3, candidates=POOL, references=0)
    r = runner.invoke(app, ["plan", "--robot", "planar-rr", "--n", "3", "--out", "unused.csv", "--samples", "200",
                            "--criterion", "magic"])
    assert r.exit_code != 0 and "criterion must be 'variance' or 'entropy'" in r.output
