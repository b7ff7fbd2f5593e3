"""Putting a calibration to use on the simulated 6-axis arm: compensated programs and the exported geometry
(issue 20, items 1 and 2).

The "real" arm is ``datasets.spatial_benchmark`` 's (a UR5e with DH errors, joint offsets, gear errors and
gravity compliance; 20 um noise on the training positions), calibrated by the default method (``auto``, what
``diffeocal calibrate`` fits) on N = 200 measurements. Then:

* **Cartesian targets**: 200 positions the real arm reaches (``real(q_t)``, ``q_t`` uniform within its joint
  limits), compensated by ``calibrators.compensate.compensate_targets`` (``diffeocal compensate --targets``).
  Reported: the reach error ``|real(q') - y|`` against the model's own held-out error (mean over 2000 test
  postures; the issue asks for a mean reach error within 1.2x of it) and against the uncompensated program
  (the nominal model's IK, started at ``q_t + 0.1 rad`` as in ``spatial_6axis``).
* **A joint path**: 500 consecutive postures of a smooth path through the workspace (each joint a sine of its
  own frequency and phase about the middle of its range), taught on the nominal model, corrected by
  ``compensate_joints`` (``diffeocal compensate --joints``): ``|real(q') - k0(q)|`` against ``|real(q) -
  k0(q)|``, the largest correction, the largest change of a correction between consecutive postures, the rows
  corrected by more than ``max_jump`` (branch flips) and the rows near a singularity.
* **Export**: the parametric stage as URDF (``calibrators.export.export_model``), loaded by yourdfpy, against
  the stage's predictions at the 2000 test postures (largest difference), the DH table read back by
  ``load_robot``, and the held-out error of the exported geometric model beside the full calibration's.

Writes ``compensate.json`` and ``compensate.md`` (stamped) to ``--out`` (default ``docs/results``).

    python -m benchmarks.compensate                          # N = 200 (minutes on 2 cores)
    python -m benchmarks.compensate --out /tmp/comp --quick  # N = 40, 50 targets, 100 postures
"""

from __future__ import annotations

import argparse
import io
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import RESULTS, write_result
from diffeocal.calibrators import build
from diffeocal.calibrators.compensate import MAX_JUMP, compensate_joints, compensate_targets, program_frame
from diffeocal.calibrators.export import export_model, exported_accuracy
from diffeocal.calibrators.ik import nominal_ik
from diffeocal.datasets import spatial_benchmark
from diffeocal.robots import load_robot
from diffeocal.robots.simulated import ElastoGeometricArm, sample_configurations
from diffeocal.core.errors import summary


def joint_path(lower, upper, n: int, seed: int) -> np.ndarray:
    """``n`` consecutive postures: joint ``j`` at ``mid_j + A_j sin(2 pi f_j t + phi_j)``, ``t`` in [0, 1],
    ``A_j`` a third of the (at most 2 pi wide) range, ``f_j`` in [0.5, 2] turns, phases seeded."""
    rng = np.random.default_rng([seed, 6])
    lo, hi = np.maximum(np.asarray(lower), -np.pi), np.minimum(np.asarray(upper), np.pi)
    mid, amp = 0.5 * (lo + hi), (hi - lo) / 3
    f, phi = rng.uniform(0.5, 2.0, lo.size), rng.uniform(0, 2 * np.pi, lo.size)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return mid + amp * np.sin(2 * np.pi * f * t + phi)


def urdf_reproduction(text: str, stage, q: np.ndarray, sensor: str, tool: str) -> float:
    """Largest ``|p_urdf(q) - stage.predict(q)|`` (metres), ``p_urdf`` the tool link's position in the sensor
    link as yourdfpy computes it from the exported URDF."""
    import yourdfpy

    u = yourdfpy.URDF.load(io.StringIO(text), build_scene_graph=True, load_meshes=False,
                           load_collision_meshes=False)
    names = u.actuated_joint_names
    pred = np.asarray(stage.predict(q), dtype=float)
    worst = 0.0
    for qi, pi in zip(q, pred):
        u.update_cfg(dict(zip(names, qi)))
        worst = max(worst, float(np.linalg.norm(u.get_transform(frame_to=tool, frame_from=sensor)[:3, 3] - pi[:3])))
    return worst


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    ap.add_argument("--n-train", type=int, default=200)
    ap.add_argument("--n-test", type=int, default=2000)
    ap.add_argument("--n-targets", type=int, default=200)
    ap.add_argument("--n-path", type=int, default=500)
    ap.add_argument("--method", default="auto", help="calibration method (default auto, the CLI's default)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="N = 40, 200 test postures, 50 targets, 100 postures")
    a = ap.parse_args(argv)
    if a.quick:
        a.n_train, a.n_test, a.n_targets, a.n_path = 40, 200, 50, 100
    t_start = time.perf_counter()
    bench = spatial_benchmark(a.n_train, a.n_test, seed=a.seed)
    real, robot = ElastoGeometricArm(seed=a.seed), load_robot("ur5e")
    t0 = time.perf_counter()
    cal = build(a.method, robot).fit(bench.x_train, bench.y_train)
    fit_s = time.perf_counter() - t0
    fitted = getattr(cal, "chosen_", cal)
    held_out = np.linalg.norm(cal.predict(bench.x_test) - bench.y_test, axis=1)
    print(f"{a.method} ({fitted.method}): held-out mean {1e3 * held_out.mean():.4f} mm, fit "
          f"{fit_s:.0f} s", flush=True)

    # Cartesian targets inside the real workspace.
    q_t = sample_configurations(a.n_targets, real.lower, real.upper, seed=np.random.default_rng([a.seed, 5]))
    y = real(q_t)
    q_nom = nominal_ik(robot, y, q0=q_t + 0.1).q
    before = np.linalg.norm(real(q_nom) - y, axis=1)
    t0 = time.perf_counter()
    ct = compensate_targets(cal, y)
    targets_s = time.perf_counter() - t0
    after = np.linalg.norm(real(ct.q) - y, axis=1)
    ratio = float(after.mean() / held_out.mean())
    print(f"targets: uncompensated {1e3 * before.mean():.4f} mm, compensated {1e3 * after.mean():.4f} mm "
          f"({ratio:.3f}x held-out), {int(ct.reached.sum())}/{len(y)} reached on the model, {targets_s:.0f} s",
          flush=True)

    # A joint path taught on the nominal model.
    q_path = joint_path(real.lower, real.upper, a.n_path, a.seed)
    meant = np.asarray(jax.vmap(robot.fk)(jnp.asarray(q_path)))
    frame, why = program_frame(cal)  # the measurements are in the robot's base frame: "sensor" expected
    print(f"program frame: {frame} ({why})", flush=True)
    t0 = time.perf_counter()
    cj = compensate_joints(cal, q_path)
    joints_s = time.perf_counter() - t0
    path_before = np.linalg.norm(real(q_path) - meant, axis=1)
    path_after = np.linalg.norm(real(cj.q) - meant, axis=1)
    path_step = float(np.max(np.abs(np.diff(q_path, axis=0))))
    print(f"path: uncompensated {1e3 * path_before.mean():.4f} mm, compensated {1e3 * path_after.mean():.4f} mm, "
          f"{int(cj.flipped.sum())} flips, max jump {cj.jump.max():.2e} rad, {joints_s:.0f} s", flush=True)

    # The exported geometric part.
    exp = export_model(cal, "urdf")
    urdf_err = urdf_reproduction(exp.text, exp.stage, bench.x_test, "measurement_frame", "measured_point")
    toml = export_model(cal, "dh").text
    tmp = Path(a.out) / ".compensate_export.toml"
    tmp.parent.mkdir(parents=True, exist_ok=True)
    tmp.write_text(toml)
    try:
        back = load_robot(str(tmp))
    finally:
        tmp.unlink()
    dh_err = float(np.max(np.linalg.norm(np.asarray(jax.vmap(back.fk)(jnp.asarray(bench.x_test)))
                                         - np.asarray(exp.stage.predict(bench.x_test)), axis=1)))
    acc = exported_accuracy(cal, bench.x_test, bench.y_test)
    print(f"export: URDF reproduction {urdf_err:.2e} m, DH {dh_err:.2e} m; held-out exported "
          f"{1e3 * acc['exported']['mean']:.4f} mm vs full {1e3 * acc['full']['mean']:.4f} mm", flush=True)

    mm = lambda s: {k: 1e3 * v for k, v in summary(s).items()}  # noqa: E731
    results = {
        "method": a.method, "fitted": fitted.method, "fit_seconds": fit_s,
        "held_out_mm": mm(held_out),
        "targets": {"n": len(y), "uncompensated_mm": mm(before), "compensated_mm": mm(after),
                    "ratio_to_held_out": ratio, "reached_on_model": int(ct.reached.sum()),
                    "near_singular": int(ct.singular.sum()), "seconds": targets_s},
        "path": {"n": int(a.n_path), "frame": frame, "frame_reason": why, "largest_step_rad": path_step,
                 "uncompensated_mm": mm(path_before),
                 "compensated_mm": mm(path_after), "reached_on_model": int(cj.reached.sum()),
                 "max_correction_rad": float(np.abs(cj.correction).max()), "max_jump_rad": float(cj.jump.max()),
                 "flips": int(cj.flipped.sum()), "jumps_over_bound": int((cj.jump > MAX_JUMP).sum()),
                 "bound_rad": MAX_JUMP, "near_singular": int(cj.singular.sum()), "seconds": joints_s},
        "export": {"stage": exp.stage.method, "urdf_reproduction_m": urdf_err, "dh_reproduction_m": dh_err,
                   "held_out_exported_mm": {k: 1e3 * v for k, v in acc["exported"].items()},
                   "held_out_full_mm": {k: 1e3 * v for k, v in acc["full"].items()}},
    }
    r = results
    f = lambda s: f"{s['mean']:.4f} | {s['p95']:.4f} | {s['max']:.4f}"  # noqa: E731
    lines = [f"Simulated UR5e (`datasets.spatial_benchmark`, seed {a.seed}), calibrated by `{a.method}` (fitted "
             f"{r['fitted']}) on N = {a.n_train} measurements with 20 um noise in {fit_s:.0f} s; held-out error over "
             f"{a.n_test} test postures: mean {r['held_out_mm']['mean']:.4f} mm.", "",
             "| program | mean [mm] | p95 [mm] | max [mm] |", "|---|---|---|---|",
             f"| {len(y)} Cartesian targets, uncompensated (nominal IK) | {f(r['targets']['uncompensated_mm'])} |",
             f"| {len(y)} Cartesian targets, compensated (`compensate --targets`) | "
             f"{f(r['targets']['compensated_mm'])} |",
             f"| {a.n_path}-posture joint path, uncompensated | {f(r['path']['uncompensated_mm'])} |",
             f"| {a.n_path}-posture joint path, compensated (`compensate --joints`) | "
             f"{f(r['path']['compensated_mm'])} |", "",
             f"Cartesian targets: mean reach error {ratio:.3f}x the model's held-out error (the issue asks for at most "
             f"1.2x); {r['targets']['reached_on_model']} of {len(y)} reached on the model; {targets_s:.0f} s.",
             "",
             f"Joint path (largest joint step between consecutive postures {path_step:.3f} rad; the program's "
             f"poses taken in the {frame} frame: {why}): "
             f"{r['path']['flips']} branch flips (corrections over {MAX_JUMP:g} rad), largest correction "
             f"{r['path']['max_correction_rad']:.4f} rad, largest change of a correction between consecutive "
             f"postures {r['path']['max_jump_rad']:.2e} rad, {r['path']['near_singular']} postures near a "
             f"singularity; {r['path']['reached_on_model']} of {a.n_path} reached on the model; {joints_s:.0f} s.",
             "",
             f"Export of the {exp.stage.method} stage: the URDF loaded by yourdfpy reproduces the stage's predictions "
             f"to {urdf_err:.1e} m (largest over {a.n_test} postures), the DH table read back by `load_robot` to "
             f"{dh_err:.1e} m. Held-out error of the exported geometric model: mean "
             f"{r['export']['held_out_exported_mm']['mean']:.4f} mm (p95 "
             f"{r['export']['held_out_exported_mm']['p95']:.4f}), of the full calibration "
             f"{r['export']['held_out_full_mm']['mean']:.4f} mm (p95 {r['export']['held_out_full_mm']['p95']:.4f}).",
             ]
    table = "\n".join(lines)
    print(table)
    info = {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()}, "results": results,
            "seconds": time.perf_counter() - t_start}
    write_result("compensate", a.out, info, table + f"\n\nTotal {info['seconds']:.0f} s.", argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
