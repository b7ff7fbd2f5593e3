"""Drift checks on the simulated 6-axis arm (issue 20, item 3): does ``diffeocal drift`` see a 0.1 mm change of
one link length or a 0.01 deg change of one joint offset between two calibrations from independent noisy sets,
and does it stay quiet between two calibrations of the unchanged robot? And ``diffeocal validate`` on fresh
measurements of the unchanged and the changed robot.

For each seed ``s`` the "real" arm is ``robots.simulated.ElastoGeometricArm(seed=s)`` (a UR5e with DH errors,
joint offsets, gear errors and gravity compliance, as in ``datasets.spatial_benchmark``), and two changed copies
of it: the upper arm (DH ``a[1]``, -0.425 m) 0.1 mm longer, and the shoulder joint's (joint 2) zero offset
0.01 deg larger. Four independent measurement sets of ``N`` postures uniform within the joint limits, 20 um
noise: two of the unchanged arm (``A``, ``B``), one of each changed arm (``L``, ``O``), each calibrated by
``--method`` (default ``parametric+diffeo-linear`` with its kernels chosen by leave-one-out, the linearization
of what ``auto`` fits on this arm at a fraction of its time: the two have the same predictive uncertainty,
``docs/results/uncertainty.md``). Then :func:`diffeocal.calibrators.drift.compare_models` of ``A`` against
``B`` (a false alarm if it says drifted), ``L`` and ``O`` (detections), at the default 500 postures and
``alpha``, ``threshold = 0``; and :func:`~diffeocal.calibrators.drift.validate` of ``A`` on ``--n-val`` fresh
measurements (20 um noise) of each arm.

The kernel norm of the difference of the fields (``field_distance``) needs both kernel stages on the same
kernels, which independent leave-one-out selections never give: so ``B``, ``L`` and ``O`` are also refitted at
``A``'s selected kernels (``--no-auto`` with its widths, gamma and sigma), and the distance of those to ``A``
reported beside the drift decision at shared kernels.

Writes ``drift.json`` and ``drift.md`` (stamped) to ``--out`` (default ``docs/results``).

    python -m benchmarks.drift                          # N = 100, seeds 0..7 (about an hour on 2 cores)
    python -m benchmarks.drift --out /tmp/drift --quick  # N = 30, seeds 0, 1, 100 postures
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks._common import RESULTS, write_result
from diffeocal.calibrators import build
from diffeocal.calibrators.drift import ALPHA, compare_models, field_distance, validate
from diffeocal.robots import load_robot
from diffeocal.robots.simulated import ElastoGeometricArm, measurement_noise, sample_configurations

LINK = 1  # DH a[1], the upper arm (-0.425 m)
# The comparisons per seed: three calibrations of the unchanged arm (A, B, C: three pairs under no change, not
# independent of each other) and each changed one against A and against B.
PAIRS = {"A-B": "null", "A-C": "null", "B-C": "null", "A-L": "link", "B-L": "link", "A-O": "offset",
         "B-O": "offset"}
JOINT = 1  # joint 2, the shoulder


def changed_arms(arm: ElastoGeometricArm, link_m: float, offset_deg: float):
    """``(link, offset)``: ``arm`` with the upper arm ``link_m`` longer (``|a[1]|``) and with joint 2's zero offset
    ``offset_deg`` larger; every other error (and the compliance, calibrated on the unchanged geometry) kept."""
    out = []
    for key, k, dv in (("a", LINK, -link_m), ("offset", JOINT, np.radians(offset_deg))):
        new = replace(arm)
        e = {n: np.array(v, dtype=float) for n, v in arm.errors.items()}
        e[key][k] += dv
        object.__setattr__(new, "errors", e)
        out.append(new)
    return tuple(out)


def measure(real, n: int, seed: int, stream: int, noise: float):
    q = sample_configurations(n, real.lower, real.upper, seed=np.random.default_rng([seed, stream, 0]))
    return q, measurement_noise(real(q), sigma=noise, seed=np.random.default_rng([seed, stream, 1]))


def shared_kernels(cal) -> dict:
    """The kernel stage's selected widths, gamma and sigma, as fixed options (``--no-auto``)."""
    stage = getattr(cal, "second_", cal)
    h = stage.hyperparameters
    return {"auto": False, "joint_width": np.asarray(h["joint_width"], dtype=float).tolist(),
            "task_width": float(h["task_width"]), "gamma": float(h["gamma"]), "sigma": float(h["sigma"])}


def drift_row(rep, truth: np.ndarray | None) -> dict:
    s = rep.significance
    row = {"drifted": bool(rep.drifted), "p_value": s.p_value, "statistic": s.statistic, "dof": s.dof, "n": s.n,
           "effective_dof": s.effective_dof, "method": s.method,
           "change_mm": {k: 1e3 * v for k, v in rep.stats(rep.position).items()},
           "sigma_median_mm": None if rep.sigma is None else 1e3 * float(np.nanmedian(rep.sigma)),
           "top_joint": rep.regions[0].name, "top_eta2": rep.regions[0].eta2}
    if truth is not None:
        t = np.linalg.norm(truth, axis=1)[rep.inside]
        row["true_change_mm"] = {"mean": 1e3 * float(t.mean()), "max": 1e3 * float(t.max())}
        row["estimate_error_mm"] = 1e3 * float(np.sqrt(np.mean(np.sum((rep.change[rep.inside, :3]
                                                                        - truth[rep.inside]) ** 2, axis=1))))
    return row


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=RESULTS, help="output folder (default docs/results)")
    ap.add_argument("--n-train", type=int, default=100)
    ap.add_argument("--n-val", type=int, default=50, help="fresh measurements for validate")
    ap.add_argument("--seeds", default=None, help="comma-separated (default 0..7; --quick: 0,1)")
    ap.add_argument("--samples", type=int, default=None, help="postures drift compares at (default the library's, "
                    "300 for positions)")
    ap.add_argument("--alpha", type=float, default=ALPHA)
    ap.add_argument("--noise", type=float, default=20e-6)
    ap.add_argument("--link-mm", type=float, default=0.1)
    ap.add_argument("--offset-deg", type=float, default=0.01)
    ap.add_argument("--method", default="parametric+diffeo-linear")
    ap.add_argument("--quick", action="store_true", help="N = 30, seeds 0 and 1, 100 postures")
    a = ap.parse_args(argv)
    if a.quick:  # the smoke run's sizes, where not given
        a.n_train, a.n_val = 30, 30
        a.seeds = a.seeds or "0,1"
        a.samples = a.samples or 100
    a.seeds = a.seeds or "0,1,2,3,4,5,6,7"
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    robot = load_robot("ur5e")
    t_start = time.perf_counter()
    rows = []
    for seed in seeds:
        t0 = time.perf_counter()
        arm = ElastoGeometricArm(seed=seed)
        link, offset = changed_arms(arm, 1e-3 * a.link_mm, a.offset_deg)
        arms = {"A": arm, "B": arm, "C": arm, "L": link, "O": offset}
        data = {k: measure(r, a.n_train, seed, i + 1, a.noise) for i, (k, r) in enumerate(arms.items())}
        fits, fit_s = {}, {}
        for k, (q, y) in data.items():
            t = time.perf_counter()
            fits[k] = build(a.method, robot, diffeo={"auto": True}).fit(q, y)
            fit_s[k] = time.perf_counter() - t
        fixed = shared_kernels(fits["A"]) if getattr(fits["A"], "second_", None) is not None else None
        shared = {}
        if fixed is not None:
            for k in ("B", "L", "O"):
                shared[k] = build(a.method, robot, diffeo=fixed).fit(*data[k])
        row = {"seed": seed, "fit_seconds": fit_s, "pairs": {}, "shared_kernels": {}, "validate": {}}
        t = time.perf_counter()
        for pair in PAIRS:
            first, second = pair.split("-")
            rep = compare_models(fits[first], fits[second], samples=a.samples, seed=seed, alpha=a.alpha)
            truth = arms[second](rep.q) - arms[first](rep.q)
            row["pairs"][pair] = drift_row(rep, truth)
        for k in shared:
            rs = compare_models(fits["A"], shared[k], samples=a.samples, seed=seed, alpha=a.alpha)
            fd = field_distance(fits["A"], shared[k])
            row["shared_kernels"][k] = {**drift_row(rs, arms[k](rs.q) - arm(rs.q)), "field_distance": fd.value,
                                        "field_norm_a": fd.norm_a, "field_reason": fd.reason}
        row["compare_seconds"] = (time.perf_counter() - t) / (len(PAIRS) + len(shared))
        for k, real in (("A", arm), ("L", link), ("O", offset)):
            qv, yv = measure(real, a.n_val, seed, 10 + "ALO".index(k), a.noise)
            v = validate(fits["A"], qv, yv, alpha=a.alpha)
            row["validate"][k] = {"ok": bool(v.ok), "p_value": v.significance.p_value,
                                  "statistic": v.significance.statistic, "within": v.within,
                                  "error_mm": {kk: 1e3 * vv for kk, vv in v.stats(v.position).items()}}
        row["seconds"] = time.perf_counter() - t0
        rows.append(row)
        # after every seed: a run cut short still leaves the seeds it finished, stamped
        write_result("drift", a.out, {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
                                      "summary": summarize(rows), "rows": rows,
                                      "seconds": time.perf_counter() - t_start},
                     render({"args": vars(a) | {"out": str(a.out)}, "summary": summarize(rows), "rows": rows,
                             "seconds": time.perf_counter() - t_start}), argv=argv)
        p = row["pairs"]
        print(f"seed {seed}: " + ", ".join(f"{k} {'DRIFT' if v['drifted'] else 'same'} (p {v['p_value']:.3g}, T "
                                           f"{v['statistic']:.2f})" for k, v in p.items())
              + f"; validate ok {[row['validate'][k]['ok'] for k in 'ALO']}; fits "
              f"{np.mean(list(fit_s.values())):.0f} s, {row['seconds']:.0f} s", flush=True)

    total = time.perf_counter() - t_start
    summary = summarize(rows)
    body = render({"args": vars(a) | {"out": str(a.out)}, "summary": summary, "rows": rows, "seconds": total})
    print(body)
    write_result("drift", a.out, {"args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
                                  "summary": summary, "rows": rows, "seconds": total}, body, argv=argv)
    return 0


def summarize(rows: list) -> dict:
    n = len(rows)

    def rate(f):
        return sum(1 for r in rows if f(r)) / n

    def pair_rate(kind):
        trials = [r["pairs"][p]["drifted"] for r in rows for p in PAIRS if PAIRS[p] == kind]
        return {"rate": sum(trials) / len(trials), "hits": int(sum(trials)), "trials": len(trials)}

    summary = {
        "seeds": n,
        "false_alarm": pair_rate("null"),
        "detect_link": pair_rate("link"),
        "detect_offset": pair_rate("offset"),
        "validate_ok_unchanged": rate(lambda r: r["validate"]["A"]["ok"]),
        "validate_out_link": rate(lambda r: not r["validate"]["L"]["ok"]),
        "validate_out_offset": rate(lambda r: not r["validate"]["O"]["ok"]),
        "null_statistic_over_dof": [r["pairs"][p]["statistic"] / r["pairs"][p]["dof"] for r in rows for p in PAIRS
                                    if PAIRS[p] == "null"],
        "validate_null_statistic_over_dof": [r["validate"]["A"]["statistic"] / 3 for r in rows],
    }
    if all(r["shared_kernels"] for r in rows):
        summary.update({
            "shared_false_alarm": rate(lambda r: r["shared_kernels"]["B"]["drifted"]),
            "shared_detect_link": rate(lambda r: r["shared_kernels"]["L"]["drifted"]),
            "shared_detect_offset": rate(lambda r: r["shared_kernels"]["O"]["drifted"]),
        })
    return summary


def render(r: dict) -> str:
    a, s, rows = r["args"], r["summary"], r["rows"]
    n = s["seeds"]
    pct = lambda v: f"{100 * v:.0f}% ({round(v * n)}/{n})"  # noqa: E731
    tr = lambda d: f"{100 * d['rate']:.0f}% ({d['hits']}/{d['trials']})"  # noqa: E731
    med = lambda vals: float(np.median(vals))  # noqa: E731
    pk = lambda kind: med([row["pairs"][p]["p_value"] for row in rows for p in PAIRS if PAIRS[p] == kind])  # noqa: E731
    pv = lambda k, w: med([row[w][k]["p_value"] for row in rows])  # noqa: E731
    samples = rows[0]["pairs"]["A-B"]["n"] if rows else "?"
    lines = [
        f"Simulated UR5e (`robots.simulated.ElastoGeometricArm`, seeds {a['seeds']}): per seed five independent sets "
        f"of N = {a['n_train']} postures uniform within the joint limits with {1e6 * a['noise']:.0f} um noise: three "
        f"of the unchanged arm (A, B, C), one with the upper arm (DH a[1]) {a['link_mm']:g} mm longer (L), one with "
        f"joint 2's offset {a['offset_deg']:g} deg larger (O); each calibrated by `{a['method']}` (kernels by "
        f"leave-one-out). `compare_models` (`diffeocal drift`) at {samples} postures, alpha {a['alpha']:g}, "
        f"threshold 0: A-B, A-C, B-C under no change (three pairs per seed, not independent of each other), L and O "
        f"each against A and B; `validate` (`diffeocal validate`) of A on {a['n_val']} fresh measurements of each "
        f"arm.", "",
        "| check | rate | median p-value |", "|---|---|---|",
        f"| drift between calibrations of the unchanged arm: false alarms | {tr(s['false_alarm'])} | {pk('null'):.3g} |",
        f"| drift, link +{a['link_mm']:g} mm: detected | {tr(s['detect_link'])} | {pk('link'):.3g} |",
        f"| drift, offset +{a['offset_deg']:g} deg: detected | {tr(s['detect_offset'])} | {pk('offset'):.3g} |",
        f"| validate A on the unchanged arm: within calibration | {pct(s['validate_ok_unchanged'])} | "
        f"{pv('A', 'validate'):.3g} |",
        f"| validate A on the arm with the longer link: out of calibration | {pct(s['validate_out_link'])} | "
        f"{pv('L', 'validate'):.3g} |",
        f"| validate A on the arm with the offset: out of calibration | {pct(s['validate_out_offset'])} | "
        f"{pv('O', 'validate'):.3g} |",
    ]
    if "shared_false_alarm" in s:
        lines += [
            f"| drift, B refitted at A's kernels: false alarms | {pct(s['shared_false_alarm'])} | "
            f"{pv('B', 'shared_kernels'):.3g} |",
            f"| drift, L refitted at A's kernels: detected | {pct(s['shared_detect_link'])} | "
            f"{pv('L', 'shared_kernels'):.3g} |",
            f"| drift, O refitted at A's kernels: detected | {pct(s['shared_detect_offset'])} | "
            f"{pv('O', 'shared_kernels'):.3g} |"]
    nb = s["null_statistic_over_dof"]
    vb = s["validate_null_statistic_over_dof"]
    lines += ["", f"Calibration of the uncertainty under no change: the statistic T over its expectation D "
              f"(1 where the predicted covariance is right) was {min(nb):.2f} to {max(nb):.2f} (median {med(nb):.2f}) "
              f"for drift between calibrations of the unchanged arm, whose covariance C_a + C_b counts the two models' "
              f"shared error twice, and {min(vb):.2f} to {max(vb):.2f} (median {med(vb):.2f}) for validate on the "
              f"unchanged arm.", "",
              "Per seed (position changes in mm over the postures, estimated and true: the real arms' difference at "
              "the same postures; p-values):", "",
              "| seed | A-B / A-C / B-C max change | their p | A-L mean / max (true) | A-L, B-L p | A-O mean / max "
              "(true) | A-O, B-O p | validate p (A / L / O) | fit [s] |",
              "|---|---|---|---|---|---|---|---|---|"]
    for row in rows:
        p, v = row["pairs"], row["validate"]
        ch = lambda k: (f"{p[k]['change_mm']['mean']:.3f} / {p[k]['change_mm']['max']:.3f} "  # noqa: E731
                        f"({p[k]['true_change_mm']['mean']:.3f} / {p[k]['true_change_mm']['max']:.3f})")
        nulls = [k for k in PAIRS if PAIRS[k] == "null"]
        maxes = " / ".join(f"{p[k]['change_mm']['max']:.3f}" for k in nulls)
        ps = ", ".join(f"{p[k]['p_value']:.2g}" for k in nulls)
        lines.append(f"| {row['seed']} | {maxes} | {ps} | {ch('A-L')} | "
                     f"{p['A-L']['p_value']:.2g}, {p['B-L']['p_value']:.2g} | {ch('A-O')} | "
                     f"{p['A-O']['p_value']:.2g}, {p['B-O']['p_value']:.2g} | "
                     f"{v['A']['p_value']:.2g} / {v['L']['p_value']:.2g} / {v['O']['p_value']:.2g} | "
                     f"{np.mean(list(row['fit_seconds'].values())):.0f} |")
    if rows and all(row["shared_kernels"] for row in rows):
        fd = {k: [row["shared_kernels"][k]["field_distance"] for row in rows] for k in "BLO"}
        na = med([row["shared_kernels"]["B"]["field_norm_a"] for row in rows])
        lines += ["", f"Kernel norm of the difference of the kernel stages' fields, B, L and O refitted at A's kernels "
                  f"(median |v_A| = {na:.3g}): A vs B {med(fd['B']):.3g} (range {min(fd['B']):.3g} to "
                  f"{max(fd['B']):.3g}), A vs L {med(fd['L']):.3g} ({min(fd['L']):.3g} to {max(fd['L']):.3g}), A vs O "
                  f"{med(fd['O']):.3g} ({min(fd['O']):.3g} to {max(fd['O']):.3g}). The fields carry what the "
                  f"parametric stage leaves; a change that stage absorbs (a link length, an offset) need not move "
                  f"them, so this distance describes the nonparametric part and is not the test."]
    vA = [row["validate"]["A"]["within"] for row in rows]
    lines += ["", f"validate on the unchanged arm: {100 * med([w['1'] for w in vA]):.1f}% of the position coordinates "
              f"within 1 predicted sigma and {100 * med([w['2'] for w in vA]):.1f}% within 2 (medians over seeds; "
              f"Gaussian: 68.3% and 95.4%).", "",
              f"Time: {r['seconds']:.0f} s in all; per seed about {med([row['seconds'] for row in rows]):.0f} s, a "
              f"comparison {med([row['compare_seconds'] for row in rows]):.1f} s."]
    return "\n".join(lines)


if __name__ == "__main__":
    raise SystemExit(main())
