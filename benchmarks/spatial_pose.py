"""Full-pose calibration on the simulated 6-axis arm (docs/method.md section 7; issue 5, item 3).

The "real" arm is ``robots.simulated.ElastoGeometricArm`` (a UR5e with DH errors, joint offsets, gear
errors and gravity compliance); the measurements are full poses of its flange frame at the tool point, as a
6-D laser tracker or a camera gives them, with noise ``--noise`` metres per axis on the position and
``--noise-rot`` radians on the orientation (training set only). Methods, all with the task space of full
poses (``task="pose"``, ``--orientation-scale`` metres per radian in the data term and the task kernel):

* ``nominal``: the UR5e's public DH table, uncalibrated;
* ``parametric``: Levenberg-Marquardt on every DH, base and tool parameter, on the pose residual;
* ``parametric+diffeo-linear`` and ``parametric+diffeo``: Calibration by Diffeomorphisms on the identified
  model, with ``psi`` a diffeomorphism of SE(3) (``core.poseflow``) and hyperparameters chosen by
  leave-one-out (``auto=True``).

Reported per method: position error (mm) and orientation error (degrees, the angle of ``R^T R_true``) on a
held-out test set (mean, p95, max), the orientation reduction factor against the nominal model, and the fit
time. Writes ``spatial_pose.json`` and ``spatial_pose.md`` (stamped) to ``--out`` (default ``docs/results``).

    python -m benchmarks.spatial_pose                               # N = 200 (a few minutes on 2 cores)
    python -m benchmarks.spatial_pose --out /tmp/pose --quick       # N = 40, small test set
    python -m benchmarks.spatial_pose --marker-turn 30              # a marker frame turned on the flange

With ``--marker-turn DEG`` the real arm's measured frame is turned by ``DEG`` degrees on the flange (about the
axis (1, 2, 3)), as a marker or a tool mounted at an angle is, and two more rows show what the parametric
stage gives without identifying that turn (``tool_rpy``): alone, and with the diffeomorphic stage after it.
Writes ``spatial_pose_turned.{json,md}`` then.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.transform import Rotation

from benchmarks._common import RESULTS, write_result
from diffeocal.calibrators import ParametricCalibrator, ParametricThenDiffeo, ParametricThenDiffeoLinear
from diffeocal.robots import load_robot
from diffeocal.core.so3 import np_pose_errors, np_transform_to_pose
from diffeocal.robots.simulated import ElastoGeometricArm, measurement_noise, sample_configurations


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    ap.add_argument("--n-train", type=int, default=200)
    ap.add_argument("--n-test", type=int, default=2000)
    ap.add_argument("--noise", type=float, default=20e-6, help="position noise per axis (m)")
    ap.add_argument("--noise-rot", type=float, default=1e-4, help="orientation noise per axis (rad)")
    ap.add_argument("--orientation-scale", type=float, default=0.1, help="metres per radian")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="N = 40, 200 test poses")
    ap.add_argument("--marker-turn", type=float, default=0.0, help="measured frame turned on the flange (degrees)")
    a = ap.parse_args(argv)
    if a.quick:
        a.n_train, a.n_test = 40, 200
    t_start = time.perf_counter()
    real = ElastoGeometricArm(seed=a.seed)
    robot = load_robot("ur5e")
    q_train = sample_configurations(a.n_train, real.lower, real.upper, seed=np.random.default_rng([a.seed, 2]))
    q_test = sample_configurations(a.n_test, real.lower, real.upper, seed=np.random.default_rng([a.seed, 1]))
    marker = np.eye(4)
    axis = np.array([1.0, 2.0, 3.0]) / np.sqrt(14.0)
    marker[:3, :3] = Rotation.from_rotvec(np.radians(a.marker_turn) * axis).as_matrix()
    T_train = measurement_noise(real(q_train, poses=True) @ marker, sigma=a.noise, sigma_rot=a.noise_rot,
                                seed=np.random.default_rng([a.seed, 3]))
    y_train, y_test = np_transform_to_pose(T_train), np_transform_to_pose(real(q_test, poses=True) @ marker)
    opts = {"task": "pose", "orientation_scale": a.orientation_scale}
    nominal_pred = np_transform_to_pose(np.asarray(jax.vmap(robot.transform)(jnp.asarray(q_test))))
    methods = {
        "parametric": lambda: ParametricCalibrator(robot, **opts),
        "parametric+diffeo-linear": lambda: ParametricThenDiffeoLinear(robot, auto=True, **opts),
        "parametric+diffeo": lambda: ParametricThenDiffeo(robot, auto=True, **opts),
    }
    if a.marker_turn:
        unturned = [g for g in ParametricCalibrator(robot, task="pose").parameterization.default if g != "tool_rpy"]
        methods["parametric without tool_rpy"] = lambda: ParametricCalibrator(robot, unturned, **opts)
        methods["parametric without tool_rpy + diffeo"] = lambda: ParametricThenDiffeo(robot, unturned, auto=True,
                                                                                       **opts)
    rows = {}
    dp, dr = np_pose_errors(nominal_pred, y_test)
    rows["nominal"] = {"pos": dp, "rot": dr, "fit": 0.0, "note": ""}
    for name, make in methods.items():
        t0 = time.perf_counter()
        est = make().fit(q_train, y_train)
        fit = time.perf_counter() - t0
        dp, dr = np_pose_errors(est.predict(q_test), y_test)
        note = ""
        second = getattr(est, "second_", None)
        if second is not None and getattr(second, "report_", None) is not None:
            note = "converged" if second.report_.converged else "NOT converged"
        rows[name] = {"pos": dp, "rot": dr, "fit": fit, "note": note}
        print(f"{name}: {1e3 * dp.mean():.4f} mm, {np.degrees(dr.mean()):.5f} deg, {fit:.1f} s {note}", flush=True)
    nom_rot = rows["nominal"]["rot"].mean()
    turned = f", measured frame turned {a.marker_turn:g} deg on the flange" if a.marker_turn else ""
    lines = [f"Full-pose calibration, simulated UR5e-like arm{turned}, N = {a.n_train} training poses (noise "
             f"{a.noise * 1e6:.0f} um, {np.degrees(a.noise_rot):.4f} deg), {a.n_test} test poses, "
             f"orientation scale {a.orientation_scale} m/rad.", "",
             "| method | pos mean [mm] | pos p95 [mm] | rot mean [deg] | rot p95 [deg] | rot max [deg] "
             "| rot reduction | fit [s] | |", "|---|---|---|---|---|---|---|---|---|"]
    results = {}
    for name, r in rows.items():
        red = nom_rot / r["rot"].mean()
        lines.append(f"| {name} | {1e3 * r['pos'].mean():.4f} | {1e3 * np.percentile(r['pos'], 95):.4f} | "
                     f"{np.degrees(r['rot'].mean()):.5f} | {np.degrees(np.percentile(r['rot'], 95)):.5f} | "
                     f"{np.degrees(r['rot'].max()):.5f} | {red:.1f}x | {r['fit']:.1f} | {r['note']} |")
        results[name] = {"pos_mean_mm": 1e3 * float(r["pos"].mean()), "pos_p95_mm": 1e3 * float(np.percentile(r["pos"], 95)),
                         "rot_mean_deg": float(np.degrees(r["rot"].mean())),
                         "rot_p95_deg": float(np.degrees(np.percentile(r["rot"], 95))),
                         "rot_reduction": float(red), "fit_seconds": r["fit"], "note": r["note"]}
    table = "\n".join(lines)
    print(table)
    info = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()}, "results": results,
            "seconds": time.perf_counter() - t_start}
    name = "spatial_pose_turned" if a.marker_turn else "spatial_pose"
    write_result(name, a.out, info, table + f"\n\nTotal {info['seconds']:.0f} s.", module="spatial_pose", argv=argv)
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
