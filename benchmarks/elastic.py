"""Elastic robots (issue 19): joint compliance under gravity, identified with the geometry, then the
diffeomorphisms on top.

**Simulated humanoid upper body** (``benchmarks/robots/torso_arm7.urdf``: a 2-joint torso and a 7-axis arm, 9
joints, realistic link masses, the other arm and the head as fixed branches on the chest). The "real" robot is
the URDF with errors on every joint origin (``|dxyz|`` up to 1 mm per axis, ``|drpy|`` up to 0.1 deg), joint
offsets up to 0.1 deg and joint compliances (relative weights 0.5 for the torso, 1 for the shoulder, 2 for the
upper arm and elbow, 4 for the wrist) scaled so that the flange sags by ``--sag`` (default 10 mm) with the arm
stretched forward; link bending: every joint tilts under the gravity moment across its axis, with lateral
compliances of the same relative weights and twice as stiff about one of the two axes across it as about the
other (the stage's ``lateral`` model is isotropic, one lateral compliance per joint; its ``anisotropic`` one is a
symmetric 2x2 across each axis, which contains the simulated one), scaled so that bending alone moves the
stretched arm's marker by ``--bend`` (default 5 mm); joint deflection and tilts solved to convergence
(``q_a = q + C tau(q_a)``, tilts at ``q_a``, as the stage does in three fixed-point steps), with the nominal masses.
Measurements: a marker 3 cm off the flange, in a motion-capture frame (turned 30 deg, 1.3 m away), Gaussian
noise 0.5 mm per axis, 500 postures uniform within the joint limits. No gear errors: the noise floor is the
mean norm of the noise, ``sigma sqrt(8 / pi)``.
Rows (the same 400 training / 100 held-out postures): rigid frames; geometric (``parametric``, its default
parameters); geometric + elastic (``--params default,compliance``, the nominal masses); geometric + elastic +
lateral (``default,compliance,lateral``); the same with anisotropic bending (``...,lateral,anisotropic``); geometric
+ lumped elastic (compliance x mass-moment products, no
masses); each of the first four with the diffeomorphisms on top (``parametric+diffeo``, kernel choices by
leave-one-out); the default (``auto``, which tries the joint-compliance stage on a robot with link masses and
keeps it where cross-validation says it helps, not the lateral one; its choice is recorded). Compliances: the
geometric + elastic, + lateral and + anisotropic lateral fits on all 500 postures, against the simulated ones
(relative error, where identifiable), their lateral compliances beside the simulated pair; and the anisotropic
fit on the same postures without noise (what the model recovers where the noise does not hide it).

**TIAGo** (real, ``../shared/data/tiago``, 34 postures, 8-fold cross-validation as in ``benchmarks/tiago.py``; its
URDF has inertials): rigid frames, + compliance, + link corrections, + both, each with the diffeomorphisms on
top (the rigid-first pipelines, ``rigid+diffeo``, being today's default there).

Writes ``elastic.json`` and ``elastic.md`` (stamped) to ``--out`` (default ``docs/results``).

    python -m benchmarks.elastic                         # full run (about 20 min on 2 shared cores)
    python -m benchmarks.elastic --out /tmp/el --quick   # 200 postures, no diffeo rows but auto's, TIAGo parametric rows only
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from benchmarks._common import RESULTS, TIAGO, write_result
from diffeocal.calibrators import ParametricCalibrator, ParametricThenDiffeo, RigidFrames
from diffeocal.calibrators.auto import AutoCalibrator
from diffeocal.calibrators.frames import FRAME_PARAMS
from diffeocal.robots import load_urdf
from diffeocal.robots.gravity import gravity_torques, lateral_tilts
from diffeocal.resources import relieve_mappings
from diffeocal.robots.simulated import sample_configurations
from diffeocal.core.errors import summary

URDF = Path(__file__).resolve().parent / "robots" / "torso_arm7.urdf"
MARKER = (0.0, 0.03, -0.02)  # in the flange frame, metres
WEIGHTS = (0.5, 0.5, 1.0, 1.0, 2.0, 2.0, 4.0, 4.0, 4.0)
STRETCHED = (0.0, 0.0, -np.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)  # the arm forward, horizontal
ELASTIC = ["default", "compliance"]
LATERAL = [*ELASTIC, "lateral"]
ANISOTROPIC = [*LATERAL, "anisotropic"]
ANISOTROPY = (1.0, 0.5)  # the simulated lateral compliances about the two axes across each joint, relative
STATS = ("mean", "median", "p95", "max")


def nominal_robot():
    return load_urdf(URDF, tip="flange", tool=MARKER)


@dataclasses.dataclass
class SimulatedHumanoid:
    """The "real" robot of the module docstring (all draws from ``seed``)."""

    sag: float = 10e-3
    bend: float = 5e-3
    seed: int = 0

    def __post_init__(self):
        rng = np.random.default_rng([self.seed, 19])
        r0 = nominal_robot()
        n = r0.n_joints
        self.nominal = r0
        self.true_chain = dataclasses.replace(
            r0, origin_xyz=r0.origin_xyz + rng.uniform(-1e-3, 1e-3, (n, 3)),
            origin_rpy=r0.origin_rpy + np.radians(rng.uniform(-0.1, 0.1, (n, 3))),
            offsets=r0.offsets + np.radians(rng.uniform(-0.1, 0.1, n)))
        turn = np.radians(30.0)
        S = np.eye(4)
        S[:3, :3] = [[np.cos(turn), -np.sin(turn), 0.0], [np.sin(turn), np.cos(turn), 0.0], [0.0, 0.0, 1.0]]
        S[:3, 3] = (1.1, -0.5, 0.4)
        self.sensor_from_base = S
        w = np.asarray(WEIGHTS)
        q = jnp.asarray(STRETCHED)
        dq = w * np.asarray(gravity_torques(self.true_chain, q))
        h = 1e-6 / np.abs(dq).max()  # central differences: the sag is linear in the compliances' scale
        fk = self.true_chain.fk
        sag_per_unit = float(jnp.linalg.norm(fk(q + h * dq) - fk(q - h * dq))) / (2 * h)
        self.compliance = w * self.sag / sag_per_unit
        # Two axes across each joint's (local) axis, and the tilt per unit lateral compliance scale.
        ax = np.asarray(r0.axes) / np.linalg.norm(np.asarray(r0.axes), axis=1, keepdims=True)
        e1 = np.cross(ax, np.where(np.abs(ax[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]]))
        e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
        self.across = np.stack([e1, np.cross(ax, e1)], axis=1)  # (n, 2, 3)
        # compiled once: every measurement and deflection call reuses them
        self._tau = jax.jit(jax.vmap(lambda x: gravity_torques(self.true_chain, x)))
        self._unit_tilts = jax.jit(jax.vmap(lambda x: lateral_tilts(self.true_chain, x, jnp.ones(n))))
        self._tip = jax.jit(jax.vmap(lambda x, t: self.true_chain.transform(x, t)[:3, 3]))
        self.lateral = w[:, None] * np.asarray(ANISOTROPY)[None]
        tilt = np.asarray(self._tilts(q[None]))[0]
        sag_per_unit = float(jnp.linalg.norm(self.true_chain.transform(q, h * tilt)[:3, 3]
                                             - self.true_chain.transform(q, -h * tilt)[:3, 3])) / (2 * h)
        self.lateral = self.lateral * self.bend / sag_per_unit

    def _tilts(self, qa) -> np.ndarray:
        """The simulated tilts ``(M, n, 3)`` at ``qa``: the lateral gravity moment in each joint's frame
        (``lateral_tilts`` with unit compliance), split along the two axes across the joint, each scaled by its
        own compliance."""
        L = np.asarray(self._unit_tilts(jnp.asarray(qa)))
        parts = np.einsum("mia,ija->mij", L, self.across) * self.lateral[None]
        return np.einsum("mij,ija->mia", parts, self.across)

    def deflected(self, q) -> tuple[np.ndarray, np.ndarray]:
        """The deflected joint angles and tilts, ``q_a = q + C tau(q_a)`` and the tilts at ``q_a``, to convergence
        (8 fixed-point steps)."""
        qa = np.asarray(q, dtype=float)
        for _ in range(8):
            qa = q + self.compliance * np.asarray(self._tau(jnp.asarray(qa)))
        return qa, self._tilts(qa)

    def _points(self, qa, tilts) -> np.ndarray:
        return np.asarray(self._tip(jnp.asarray(qa), jnp.asarray(tilts)))

    def __call__(self, q) -> np.ndarray:
        p = self._points(*self.deflected(q))
        return p @ self.sensor_from_base[:3, :3].T + self.sensor_from_base[:3, 3]

    def deflection_at_flange(self, q) -> np.ndarray:
        """``|k(q_a) - k(q)|``: how far gravity moves the marker, per posture (metres)."""
        rigid = np.asarray(jax.vmap(self.true_chain.fk)(jnp.asarray(q)))
        return np.linalg.norm(self._points(*self.deflected(q)) - rigid, axis=1)


SIM_METHODS = {
    "rigid": ("rigid frames", lambda r: RigidFrames(r)),
    "rigid+diffeo": ("rigid + diffeo", lambda r: ParametricThenDiffeo(r, FRAME_PARAMS, auto=True)),
    "geometric": ("geometric", lambda r: ParametricCalibrator(r)),
    "geometric+diffeo": ("geometric + diffeo", lambda r: ParametricThenDiffeo(r, auto=True)),
    "geometric+elastic": ("geometric + elastic", lambda r: ParametricCalibrator(r, ELASTIC)),
    "geometric+elastic+diffeo": ("geometric + elastic + diffeo", lambda r: ParametricThenDiffeo(r, ELASTIC, auto=True)),
    "geometric+lateral": ("geometric + elastic + lateral", lambda r: ParametricCalibrator(r, LATERAL)),
    "geometric+lateral+diffeo": ("geometric + elastic + lateral + diffeo",
                                 lambda r: ParametricThenDiffeo(r, LATERAL, auto=True)),
    "geometric+anisotropic": ("geometric + elastic + anisotropic lateral",
                              lambda r: ParametricCalibrator(r, ANISOTROPIC)),
    "geometric+lumped": ("geometric + elastic, lumped (no masses)",
                         lambda r: ParametricCalibrator(r, ELASTIC, elastic_mode="lumped")),
    "auto": ("default (auto)", lambda r: AutoCalibrator(r)),
}


def _fit(make, robot, q, y, q_test, y_test) -> dict:
    relieve_mappings()  # a dozen fits of new shapes in one process (resources.relieve_mappings)
    t0 = time.perf_counter()
    est = make(robot).fit(q, y)
    seconds = time.perf_counter() - t0
    err = np.linalg.norm(est.predict(q_test) - y_test, axis=1)
    return {"test": summary(err), "fit_seconds": seconds}, est


def _auto_choice(est) -> dict:
    """What ``auto`` chose and by which scores (its ``choice_``, the parts a reader compares)."""
    c = est.choice_
    keys = ("candidates", "base", "method", "scored_by", "coverage_ratio", "loo_mean_error", "cv_mean_error",
            "elastic", "nonlinear", "reason")
    return {k: c[k] for k in keys if k in c}


def run_simulated(n: int = 500, n_test: int = 100, sigma: float = 0.5e-3, sag: float = 10e-3, bend: float = 5e-3,
                  diffeo: bool = True, lumped: bool = True, auto: bool = True, progress=print) -> dict:
    arm = SimulatedHumanoid(sag=sag, bend=bend)
    robot = arm.nominal
    q = sample_configurations(n, robot.lower, robot.upper, seed=1)
    y = arm(q) + sigma * np.random.default_rng(2).standard_normal((n, 3))
    d = arm.deflection_at_flange(q)
    test = np.zeros(n, dtype=bool)
    test[np.random.default_rng(3).choice(n, n_test, replace=False)] = True
    floor = np.linalg.norm(y[test] - arm(q[test]), axis=1)
    progress(f"simulated: {n} postures, deflection at the marker mean {1e3 * d.mean():.1f} mm, max "
             f"{1e3 * d.max():.1f} mm; noise floor (held-out) {1e3 * floor.mean():.2f} mm")
    rows = {}
    for key, (label, make) in SIM_METHODS.items():
        if ((not diffeo and key.endswith("diffeo")) or (not lumped and key == "geometric+lumped")
                or (not auto and key == "auto")):
            continue
        progress(f"{label}: fit on {n - n_test}, test on {n_test}")
        try:
            rows[key], est = _fit(make, robot, q[~test], y[~test], q[test], y[test])
        except Exception as e:  # one failing method must not hide the others' results
            rows[key] = {"error": f"{type(e).__name__}: {e}"}
            progress(f"{label}: failed ({rows[key]['error']})")
            continue
        rows[key]["label"] = label
        if key == "auto":
            rows[key]["choice"] = _auto_choice(est)
            progress(f"{label}: {est.choice_['reason']}")
        if key == "geometric+lumped":
            rep = est.report_["elastic"]
            rows[key]["lumped"] = {"n": len(rep["estimable"]) + len(rep["non_estimable"]),
                                   "estimable": len(rep["estimable"])}
        progress(f"{label}: held-out mean {1e3 * rows[key]['test']['mean']:.2f} mm ({rows[key]['fit_seconds']:.0f} s)")
    identified = {}
    exact = arm(q)
    for key, params, data in (("compliance", ELASTIC, y), ("compliance_lateral", LATERAL, y),
                              ("compliance_anisotropic", ANISOTROPIC, y),
                              ("compliance_anisotropic_exact", ANISOTROPIC, exact)):
        progress(f"compliances: {' + '.join(p for p in params if p != 'default')} on all postures"
                 + (", no noise" if data is exact else ""))
        est = ParametricCalibrator(robot, params).fit(q, data)
        rep = est.report_["elastic"]
        rows_ = []
        for i, name in enumerate(robot.joint_names):
            lab = f"compliance[{i}]"
            val, std, true = est.params_[lab], est.std_[lab], float(arm.compliance[i])
            row = {"joint": name, "true": true, "identified": val, "std": std if np.isfinite(std) else None,
                   "relative_error": abs(val - true) / true, "estimable": lab in rep["estimable"]}
            lab = f"lateral[{i}]"
            if lab in est.params_:
                row["lateral"] = {"true": arm.lateral[i].tolist(), "identified": est.params_[lab],
                                  "std": est.std_[lab] if np.isfinite(est.std_[lab]) else None,
                                  "estimable": lab in rep["estimable"]}
                if f"lateral_d[{i}]" in est.params_:  # the 2x2's eigenvalues, beside the simulated pair
                    mean, half, cross = (est.params_[f"{k}[{i}]"] for k in ("lateral", "lateral_d", "lateral_c"))
                    spread = float(np.hypot(half, cross))
                    row["lateral"]["pair"] = [mean + spread, mean - spread]
            rows_.append(row)
        identified[key] = rows_
    return {"n": n, "n_test": n_test, "sigma": sigma, "sag_stretched": sag, "bend_stretched": bend,
            "robot": str(URDF.name), "marker": list(MARKER), "deflection": summary(d), "noise_floor": summary(floor),
            "noise_floor_expected": sigma * float(np.sqrt(8 / np.pi)), "methods": rows, **identified}


TIAGO_METHODS = {
    "rigid": ("rigid frames", lambda r: RigidFrames(r)),
    "rigid+diffeo": ("rigid + diffeo (today's default)", lambda r: ParametricThenDiffeo(r, FRAME_PARAMS, auto=True)),
    "rigid+elastic": ("rigid + compliance", lambda r: ParametricCalibrator(r, [*FRAME_PARAMS, "compliance"])),
    "rigid+elastic+diffeo": ("rigid + compliance + diffeo",
                             lambda r: ParametricThenDiffeo(r, [*FRAME_PARAMS, "compliance"], auto=True)),
    "geometric": ("geometric (+ link corrections)", lambda r: ParametricCalibrator(r)),
    "geometric+diffeo": ("geometric + diffeo", lambda r: ParametricThenDiffeo(r, auto=True)),
    "geometric+elastic": ("geometric + compliance", lambda r: ParametricCalibrator(r, ELASTIC)),
    "geometric+elastic+diffeo": ("geometric + compliance + diffeo",
                                 lambda r: ParametricThenDiffeo(r, ELASTIC, auto=True)),
}


def run_tiago(data_dir: Path = TIAGO, diffeo: bool = True, n_folds: int = 8, progress=print) -> dict:
    from benchmarks.tiago import BAD_ROW, cross_validate, load

    robot, q_all, y_all = load(data_dir)
    keep = np.setdiff1d(np.arange(len(q_all)), [BAD_ROW])
    q, y = q_all[keep], y_all[keep]
    folds = np.arange(len(q)) % n_folds
    rows = {}
    for key, (label, make) in TIAGO_METHODS.items():
        if not diffeo and key.endswith("diffeo"):
            continue
        progress(f"TIAGo {label}: {n_folds}-fold cross-validation")
        try:
            rows[key] = cross_validate(make, robot, q, y, folds)
        except Exception as e:
            rows[key] = {"error": f"{type(e).__name__}: {e}"}
            progress(f"TIAGo {label}: failed ({rows[key]['error']})")
            continue
        rows[key].pop("errors", None)
        rows[key]["label"] = label
        progress(f"TIAGo {label}: mean {1e3 * rows[key]['test']['mean']:.2f} mm")
    est = ParametricCalibrator(robot, [*FRAME_PARAMS, "compliance"]).fit(q, y)
    comp = {name: {"identified": est.params_[f"compliance[{i}]"], "std": est.std_[f"compliance[{i}]"]
                   if np.isfinite(est.std_[f"compliance[{i}]"]) else None}
            for i, name in enumerate(robot.joint_names)}
    return {"n_postures": int(len(q)), "n_folds": n_folds, "dropped_rows": [BAD_ROW], "methods": rows,
            "compliance_rigid_plus": comp}


def _table(rows: dict, title: str) -> list[str]:
    out = [f"| {title} | mean [mm] | median [mm] | p95 [mm] | max [mm] | fit [s] |", "|---|---|---|---|---|---|"]
    for r in rows.values():
        if "error" in r:
            out.append(f"| {r.get('label', '?')} | failed: {r['error']} | | | | |")
            continue
        out.append(f"| {r['label']} | " + " | ".join(f"{1e3 * r['test'][s]:.2f}" for s in STATS)
                   + f" | {r['fit_seconds']:.1f} |")
    return out


def markdown(result: dict) -> str:
    out = []
    sim = result.get("simulated")
    if sim:
        m = sim["methods"]
        floor = sim["noise_floor"]["mean"]
        out += [f"**Simulated torso + 7-axis arm** ({sim['robot']}, 9 joints): {sim['n']} postures, "
                f"{sim['n'] - sim['n_test']} training / {sim['n_test']} held out; noise {1e3 * sim['sigma']:.1f} mm "
                f"per axis; gravity moves the marker by {1e3 * sim['deflection']['mean']:.1f} mm on average "
                f"(max {1e3 * sim['deflection']['max']:.1f} mm; with the arm stretched forward "
                f"{1e3 * sim['sag_stretched']:.0f} mm from the joints, {1e3 * sim.get('bend_stretched', 0):.0f} mm "
                f"from link bending). Noise floor (held-out |noise|): {1e3 * floor:.2f} mm.", ""]
        out += _table(m, "method")
        g = m.get("geometric", {})
        for key in ("geometric+elastic", "geometric+lateral", "geometric+anisotropic"):
            e = m.get(key, {})
            if "test" in g and "test" in e:
                out += ["", f"{e['label'][0].upper() + e['label'][1:]}: {e['test']['mean'] / floor:.2f}x the noise "
                            f"floor (target <= 1.3x), {g['test']['mean'] / e['test']['mean']:.1f}x below the geometric "
                            "fit (target >= 2x)."]
        a = m.get("auto", {})
        if "test" in a:
            c = a["choice"]
            out += ["", f"Default (auto): fitted {c['method']} (first stage: {c['base']}; {c.get('scored_by', '-')}), "
                    f"{a['test']['mean'] / floor:.2f}x the noise floor"
                    + (f", {g['test']['mean'] / a['test']['mean']:.1f}x below the geometric fit" if "test" in g else "")
                    + f". Its reason: {c.get('reason', '-')}."]
        lump = m.get("geometric+lumped", {}).get("lumped")
        if lump:
            out += [f"Lumped mode: {lump['n']} compliance x mass-moment products, {lump['estimable']} identifiable on "
                    "these data (the rest are structural combinations, reported and held at zero)."]
        titles = {"compliance": "geometric + elastic", "compliance_lateral": "geometric + elastic + lateral",
                  "compliance_anisotropic": "geometric + elastic + anisotropic lateral",
                  "compliance_anisotropic_exact": "geometric + elastic + anisotropic lateral, the same postures "
                                                  "without noise"}
        for key, title in titles.items():
            if key not in sim:
                continue
            lateral = key != "compliance"
            aniso = "anisotropic" in key
            out += ["", f"Compliances ({title} on all postures), rad/(N m)"
                    + ("; lateral: the simulated pair across the joint's axis, and the stage's one (isotropic) "
                       "estimate:" if lateral and not aniso else "; lateral: the simulated pair across the joint's "
                       "axis, and the two of the stage's 2x2 (its eigenvalues):" if aniso else ":"), "",
                    "| joint | simulated | identified | std | relative error | identifiable |"
                    + (" lateral, simulated | lateral, identified (std) |" if lateral else ""),
                    "|---|---|---|---|---|---|" + ("---|---|" if lateral else "")]
            for c in sim[key]:
                std = f"{c['std']:.2e}" if c["std"] is not None else "-"
                line = (f"| {c['joint']} | {c['true']:.3e} | {c['identified']:.3e} | {std} | "
                        f"{100 * c['relative_error']:.1f}% | {'yes' if c['estimable'] else 'no'} |")
                b = c.get("lateral")
                if b:
                    bstd = f"{b['std']:.1e}" if b["std"] is not None else "-"
                    got = (f"{b['pair'][0]:.2e}, {b['pair'][1]:.2e}" if "pair" in b else f"{b['identified']:.2e}")
                    line += (f" {b['true'][0]:.2e}, {b['true'][1]:.2e} | {got} ({bstd})"
                             + ("" if b["estimable"] else ", not identifiable") + " |")
                out.append(line)
    tia = result.get("tiago")
    if tia:
        out += ["", f"**TIAGo** (real, {tia['n_postures']} postures, {tia['n_folds']}-fold cross-validation, "
                "posture i in fold i mod 8, the README's bad row dropped; masses from its URDF):", ""]
        out += _table(tia["methods"], "method")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=RESULTS, help="output directory (default docs/results)")
    ap.add_argument("--quick", action="store_true", help="200 postures, no diffeo rows")
    ap.add_argument("--sag", type=float, default=10e-3, help="flange sag with the arm stretched forward (m)")
    ap.add_argument("--bend", type=float, default=5e-3, help="marker displacement from link bending alone with the arm "
                    "stretched forward (m; 0: no bending)")
    ap.add_argument("--no-tiago", action="store_true", help="the simulated robot only")
    ap.add_argument("--no-simulated", action="store_true", help="TIAGo only")
    ap.add_argument("--no-diffeo", action="store_true", help="leave out the rows with the diffeomorphisms (slow)")
    ap.add_argument("--no-lumped", action="store_true", help="leave out the lumped mode's row (slow)")
    ap.add_argument("--no-auto", action="store_true", help="leave out the default's row (auto: minutes)")
    ap.add_argument("--data", type=Path, default=TIAGO, help="directory of the TIAGo files")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    n, n_test = (200, 50) if args.quick else (500, 100)
    result = {"benchmark": "elastic"}
    if not args.no_simulated:
        result["simulated"] = run_simulated(n, n_test, sag=args.sag, bend=args.bend,
                                            diffeo=not (args.quick or args.no_diffeo),
                                            lumped=not args.no_lumped, auto=not args.no_auto)
    if not args.no_tiago and (args.data / "tiago_nov_30_64.csv").exists():
        result["tiago"] = run_tiago(args.data, diffeo=not (args.quick or args.no_diffeo))
    result["seconds"] = time.perf_counter() - t0
    print(markdown(result))
    write_result("elastic", args.out, result, markdown(result) + f"\nTotal run time {result['seconds']:.0f} s.\n",
                 argv=argv)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
