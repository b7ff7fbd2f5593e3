"""Which measurements look wrong: leave-one-out residuals of a least-squares fit, and repeated postures
whose positions disagree.

Leave-one-out (linearized at the fit, :func:`diffeocal.core.robust.leave_one_out`): with ``J: (N m, p)`` the Jacobian of the residuals ``r`` in the
identified parameters and ``U`` the left singular vectors of its rank ``k``, the hat matrix is
``H = U U^T``, and removing measurement ``i`` (its ``m`` coordinates together) changes its residual to

    ``e_i = (I - H_ii)^-1 r_i``   (``H_ii`` the ``m x m`` diagonal block),

exact for a linear model. A measurement is flagged when ``|e_i|`` exceeds the ``1 - alpha / N`` quantile
of ``|e|`` for Gaussian errors of the scale ``s`` estimated robustly from the median of ``|e|``
(``|e| / s`` is chi-distributed with ``m`` degrees of freedom; Bonferroni over the ``N`` measurements),
so a gross error cannot inflate the scale it is judged by.

:func:`robust_fit_weights` does the same for Calibration by Diffeomorphisms (leave-one-out of the
linearized model) and gives the per-measurement weights of its robust data term (:mod:`diffeocal.core.robust`).
"""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np

from diffeocal.calibrators.frames import rigid_params
from diffeocal.calibrators.parametric import ParametricCalibrator
from diffeocal.core.robust import MISFIT, OUTLIER_FLOOR, cauchy_nll, flag, json_norms, robust_weights
from diffeocal.core.so3 import np_pose_errors
from diffeocal.robots.markers import n_points
from diffeocal.core.errors import error_norms


def inconsistent_repeats(q, y, threshold: float, q_tol: float = 1e-3, orientation_scale: float = 0.1,
                         points: int = 1) -> list[dict]:
    """Pairs of postures within ``q_tol`` of each other in every joint (radians or metres) whose measured
    positions differ by more than ``threshold`` (metres): one of the two is wrong (a stale joint reading,
    a swapped marker). ``[{"rows": (i, j), "dq": max |q_i - q_j|, "dy": |y_i - y_j|}, ...]``. For poses
    ``y: (N, 7)`` the difference is ``sqrt(|dp|^2 + (orientation_scale * angle)^2)``, as in the pose fit, and
    the pair also gives ``"dp"`` (metres) and ``"angle"`` (radians). With ``points`` measured points per row,
    ``dy`` is the RMS over them (:func:`diffeocal.core.errors.error_norms`)."""
    from scipy.spatial import cKDTree

    q, y = np.asarray(q, dtype=float), np.asarray(y, dtype=float)
    # Pairs within q_tol in the max norm from a k-d tree: the N x N table of differences that this replaced
    # needed 48 GB for 1e5 postures of a 6-axis arm.
    pairs = cKDTree(q).query_pairs(q_tol, p=np.inf, output_type="ndarray")
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else np.zeros((0, 2), dtype=int)
    i, j = pairs[:, 0], pairs[:, 1]
    dq = np.max(np.abs(q[i] - q[j]), axis=1) if len(i) else np.zeros(0)
    if y.shape[1] == 7:
        dp, angle = np_pose_errors(y[i], y[j]) if i.size else (np.zeros(0), np.zeros(0))
        dy = np.hypot(dp, orientation_scale * angle)
    else:
        dp, angle, dy = None, None, error_norms(y[i], y[j], points)
    out = []
    for k in np.flatnonzero(dy > threshold):
        pair = {"rows": (int(i[k]), int(j[k])), "dq": float(dq[k]), "dy": float(dy[k])}
        if dp is not None:
            pair.update(dp=float(dp[k]), angle=float(angle[k]))
        out.append(pair)
    return out


def check_measurements(robot, q, y, params=None, *, alpha: float = 1e-3, q_tol: float = 1e-3,
                       task: str = "position", orientation_scale: float = 0.1) -> dict:
    """A data check before calibrating: fit the rigid frames (``params=None``:
    :func:`~diffeocal.calibrators.frames.rigid_params`) or
    ``params`` by least squares, flag
    measurements by their leave-one-out residuals, and list repeated postures with disagreeing positions
    (threshold: the leave-one-out one, times sqrt 2 for a difference of two measurements).

    With full poses (``task="pose"``, ``y: (N, 7)``) residuals are 6-vectors, metres and
    ``orientation_scale`` times radians as in the pose fit: a measurement is flagged by the two together
    (chi with 6 degrees of freedom), and ``"loo_position"`` (metres) and ``"loo_orientation"`` (radians) say
    which part is off. The flagged measurements are left out and the fit and the flags redone (at most
    :data:`CHECK_ROUNDS` times, until the flags stand): a gross error pulls a least-squares fit, and its
    neighbours' leave-one-out residuals crossed the threshold with it (two good rows of 80 flagged beside a
    3 mm outlier), while a left-out measurement is judged by its prediction from the others. Returns the
    final fit's ``outliers`` report, every row's error in it, plus ``"repeats"``; ``"suspects"`` merges both
    (for a disagreeing pair, the member with the larger leave-one-out error)."""
    params = rigid_params(robot, task) if params is None else list(params)
    rep = _flag_without_flagged(robot, np.asarray(q, dtype=float), np.asarray(y, dtype=float), params, task,
                                orientation_scale, alpha)
    thr = rep["threshold"] if rep["threshold"] is not None else np.inf
    rep["repeats"] = inconsistent_repeats(q, y, np.sqrt(2.0) * thr, q_tol, orientation_scale, n_points(robot))
    loo = [np.inf if v is None else v for v in rep["loo_error"]]
    suspects = set(rep["outliers"]) | {max(p["rows"], key=lambda k: loo[k]) for p in rep["repeats"]}
    rep["suspects"] = sorted(suspects)
    rep["params"] = params
    return rep


CHECK_ROUNDS = 5  # fits of check_measurements with the flagged measurements left out, until the flags stand


def _flag_without_flagged(robot, q, y, params, task: str, orientation_scale: float, alpha: float) -> dict:
    """The parametric fit's ``outliers`` report after the rounds of :func:`check_measurements`, with every row's
    ``loo_error`` (and for poses ``loo_position``, ``loo_orientation``): the leave-one-out residual of a row
    in the fit, the prediction error of one left out."""
    keep = np.ones(len(q), dtype=bool)
    # The coordinates of one error: a posture's markers are judged as one 3-D error (core.robust.judged).
    dims = 6 if task == "pose" else (3 if n_points(robot) > 1 else robot.dim)
    for _ in range(CHECK_ROUNDS):
        with warnings.catch_warnings():  # (repeated configurations: the check lists them itself)
            warnings.filterwarnings("ignore", message="the configurations q repeat", category=UserWarning)
            est = ParametricCalibrator(robot, params, task=task, orientation_scale=orientation_scale).fit(
                q, y, sample_weight=keep.astype(float))
        rep = dict(est.report_["outliers"])
        err, pos, ang = _row_errors(est, q, y, keep, rep, task, orientation_scale)
        rep.update(flag(err[keep], dims, alpha))  # the scale and threshold of the rows in the fit, at alpha
        thr = rep["threshold"]
        flagged = np.zeros(len(q), dtype=bool) if thr is None else np.isfinite(err) & (err > thr) & (err > OUTLIER_FLOOR)
        rep.update(outliers=[int(i) for i in np.flatnonzero(flagged)], loo_error=json_norms(err))
        if task == "pose":
            rep.update(loo_position=json_norms(pos), loo_orientation=json_norms(ang))
        # (a refit needs more equations than parameters, and leaves most measurements in)
        kept = np.count_nonzero(~flagged)
        if (np.array_equal(~flagged, keep) or kept < max(3, len(q) // 2)
                or kept * est.tangent_dim <= int(est.mask.sum())):
            break
        keep = ~flagged
    return rep


def _row_errors(est, q, y, keep, rep, task: str, orientation_scale: float):
    """``(err, position, angle)`` per row: the leave-one-out residuals of the rows in the fit (``rep``'s, over
    them in order), the prediction errors of the rows left out, in the same measure (poses:
    ``sqrt(|dp|^2 + (L angle)^2)``, markers: the RMS over the points); ``position``, ``angle`` for poses."""
    n = len(q)
    err, pos, ang = np.full(n, np.inf), np.full(n, np.inf), np.full(n, np.inf)
    loo = np.array([np.inf if v is None else v for v in rep["loo_error"]], dtype=float)
    err[keep] = loo
    if task == "pose":
        pos[keep] = [np.inf if v is None else v for v in rep["loo_position"]]
        ang[keep] = [np.inf if v is None else v for v in rep["loo_orientation"]]
    out = ~keep
    if out.any():
        pred = est.predict(q[out])
        if task == "pose":
            dp, dr = np_pose_errors(pred, y[out])
            pos[out], ang[out], err[out] = dp, dr, np.hypot(dp, orientation_scale * dr)
        else:
            err[out] = error_norms(pred, y[out], n_points(est.robot))
    return err, pos, ang


def robust_fit_weights(est, q, y, rounds: int = 4, given=None):
    """Per-measurement weights of ``est``'s data term (a :class:`DiffeoCalibrator` or subclass, with
    ``loss`` and ``noise``): :func:`diffeocal.core.robust.robust_weights` at its hyperparameters.

    With ``auto`` the hyperparameters are chosen first by plain leave-one-out, which outliers bias
    (5% at 100x the noise: sigma 5x too large); then selection (weighted leave-one-out, from the
    previous choice) and weights alternate until the flagged set is unchanged and no weight moved by
    0.1 (later rounds change the held-out error by about 1%), at most ``rounds`` times. The flagged
    measurements are then left out (weight ``EXCLUDED``), the hyperparameters chosen once more without
    them (continued, and afresh from the defaults: the lower leave-one-out error wins), and the others
    reweighted. A left-out measurement stays out only while the model of the others still flags it;
    the rest are let back in and the selection redone, at most ``rounds`` times (where none is
    confirmed, the loss's weights at the soft rounds' selection stand: noise-free, the flags are the
    model's own tails). Where the model error is a sizeable part of the outliers' size (sparse data), a Cauchy
    weight alone lets an outlier pull its neighbours and inflate the scale it is judged by (8x8 grid,
    4x-error arm: 2.4x the outlier-free error soft, 0.83x left out; ``benchmarks/rr_outliers.py``). For the
    Cauchy loss this runs twice, with Cauchy and with Huber weights in the alternation, and keeps the
    outcome under which the leave-one-out residuals of all the measurements are likelier by a Cauchy law
    (:func:`~diffeocal.core.robust.cauchy_nll`; code comment).
    With the squared loss the weights stay 1; the flags are computed all the same. ``loss="auto"`` is the
    squared loss unless that flags a measurement, and then Cauchy: clean data pay nothing; the Cauchy outcome
    is kept where the measurements neither fit flagged are predicted no worse by it (median leave-one-out error),
    else the squared fit stands with none flagged (``unjudged``: error the model lacks, not outliers).
    Weights judged elsewhere (``given``, AutoCalibrator's linearization) are used as they are.
    Returns the :class:`~diffeocal.core.robust.RobustWeights` (its ``loss`` is the one used)."""
    points = n_points(est.robot)  # several markers: a posture judged by their RMS (core.robust.judged)

    def weigh(loss, excluded=()):
        return robust_weights(est.robot, est.deformation, q, y, est.hyperparameters["sigma"], loss,
                              noise=est.noise, excluded=excluded, points=points)

    if given is not None and given.weights.shape[0] == q.shape[0]:
        return given
    if est.auto:
        est._adopt(est._select(q, y))
    loss = est.loss
    if loss != "auto":
        return _robust(est, q, y, loss, weigh, rounds, points)
    squared, plain = weigh("squared"), getattr(est, "kernel_choice_", None)
    if not squared.outliers:
        return squared
    rw = _robust(est, q, y, "cauchy", weigh, rounds, points)
    if rw.unjudged:  # (it judged nothing, and says why: a comparison would hide that)
        return rw
    # Outliers pull the fit at their neighbours: weighing them down predicts the others better. Where it predicts
    # them worse, the large residuals were error the model lacks (a nominal-only kernel model of a 3-joint arm with
    # millimetres of geometric error, 10 um noise: 10 of 50 clean measurements down-weighted, 1.28x the held-out
    # error of the squared loss, 6.5x the time), and the squared fit stands.
    clean = np.ones(q.shape[0], dtype=bool)
    clean[list(squared.outliers) + list(rw.outliers)] = False
    clean &= np.isfinite(rw.errors) & np.isfinite(squared.errors)
    if clean.any() and np.median(rw.errors[clean]) > np.median(squared.errors[clean]):
        if plain is not None:
            est._adopt(plain)
        return dataclasses.replace(squared, outliers=[], unjudged=MISFIT.format(
            robust=float(np.median(rw.errors[clean])), squared=float(np.median(squared.errors[clean]))))
    return rw


def _robust(est, q, y, loss: str, weigh, rounds: int, points: int):
    """:func:`robust_fit_weights` for a given ``loss``."""
    if not est.auto or loss == "squared":
        return weigh(loss)
    if loss != "cauchy":
        return _soft_then_exclude(est, q, y, loss, loss, weigh, rounds)
    # A redescending weight lets the alternation give up a region that is hard to fit, whose weights then fall
    # further (8x8 grid of the paper's arm: the whole folded-arm edge left out, 107x the outlier-free error);
    # convex (Huber) weights cannot, but where an outlier sits on that edge they let it pull its neighbours
    # (another draw of the same grid, parametric stage first: 1.8x). So both, and the one whose leave-one-out
    # residuals of all the measurements are likelier under a Cauchy law (scale fitted, a tie to Cauchy's).
    start, paths = est.kernel_choice_, []
    for soft_loss in ("cauchy", "huber"):
        est._adopt(start)
        rw = _soft_then_exclude(est, q, y, loss, soft_loss, weigh, rounds)
        paths.append((rw, est.kernel_choice_))
    rw, choice = min(paths, key=lambda p: cauchy_nll(p[0].residuals * p[0].scale, p[0].inflation, p[0].constant,
                                                     est.tangent_dim // points))
    est._adopt(choice)
    return rw


def _soft_then_exclude(est, q, y, loss: str, soft_loss: str, weigh, rounds: int):
    """The soft rounds (selection and ``soft_loss`` weights alternating), then the confirmed exclusion with
    ``loss``'s weights (:func:`robust_fit_weights`). Leaves ``est`` at the selection of the returned weights.
    When the exclusion's ``rounds`` run out, the last left-out set stands."""
    if rounds < 1:
        return weigh(loss)
    rw = weigh(soft_loss)
    for _ in range(rounds):
        est._adopt(est._select(q, y, weights=rw.weights, start=est.kernel_choice_))
        new = weigh(soft_loss)
        settled = new.outliers == rw.outliers and float(np.max(np.abs(new.weights - rw.weights))) < 0.1
        rw = new
        if settled:
            break
    excluded, before = list(rw.outliers), est.kernel_choice_
    for _ in range(rounds):
        if not excluded:  # none confirmed: the loss's own weights at the selection the soft rounds reached
            est._adopt(before)
            return weigh(loss)
        # The selection sees only the current left-out set (points let back in come back).
        _reselect(est, q, y, weigh(soft_loss, excluded).weights)
        rw = weigh(loss, excluded)
        # Kept out only if the model of the others still finds it off: on noise-free data the flags are
        # the model's own tails (a grid edge), which their prediction from the others explains.
        confirmed = [i for i in excluded if rw.flagged(i)]
        if confirmed == excluded:
            break
        excluded = confirmed
    return rw


def _reselect(est, q, y, weights) -> None:
    """Select with ``weights`` continued from the current choice and afresh from the defaults; adopt the lower
    leave-one-out error (a tie, as on the floor, to the continued one)."""
    continued = est._select(q, y, weights=weights, start=est.kernel_choice_)
    fresh = est._select(q, y, weights=weights)
    est._adopt(continued if continued.selection.loo_rms <= fresh.selection.loo_rms else fresh)
