"""Figures (PNG) of a planar calibration, after the paper's figures 6-12. Arrays in, files out."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import Normalize  # noqa: E402

_FLOOR = 1e-16  # log10 of an exact zero error


def _log_err(err):
    return np.log10(np.maximum(err, _FLOOR))


def save_figure(fig, path, **options) -> Path:
    """Write ``fig`` to ``path`` atomically (a complete file or the old one, never half a PNG), in the format
    its suffix names."""
    from diffeocal.io.atomic import atomic_write

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path, "wb") as f:
        fig.savefig(f, format=path.suffix.lstrip(".") or "png", **options)
    return path


def _save(fig, path):
    path = save_figure(fig, path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def kinematics_surfaces(x1, x2, y, err, title, path, norm=None):
    """Both coordinates of the real kinematics over the joint torus, coloured by log10 error
    (paper figs. 6, 7). ``x1, x2, err: (G, G)``, ``y: (G, G, 2)``."""
    fig = plt.figure(figsize=(11, 4.6))
    le = _log_err(err)
    norm = norm or Normalize(le.min(), le.max())
    colors = plt.cm.viridis(norm(le))
    for k, name in enumerate(("y1 (x)", "y2 (y)")):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        ax.plot_surface(x1, x2, y[..., k], facecolors=colors, rstride=1, cstride=1, linewidth=0, shade=False)
        ax.set_xlabel("x1 [rad]")
        ax.set_ylabel("x2 [rad]")
        ax.set_zlabel(f"{name} [m]")
    sm = plt.cm.ScalarMappable(norm=norm, cmap="viridis")
    fig.colorbar(sm, ax=fig.axes, shrink=0.7, label="log10 |error| [m]")
    fig.suptitle(title)
    return _save(fig, path)


def workspace_grid(y_real, y_model, label, title, path):
    """The workspace image of the joint grid: real arm against a model (paper figs. 8, 9).
    ``y_real, y_model: (G, G, 2)``, lines of constant x1 and constant x2."""
    fig, ax = plt.subplots(figsize=(6.2, 6))
    for y, style, name in ((y_real, dict(color="k", lw=0.8), "real"), (y_model, dict(color="C3", lw=0.8, ls="--"), label)):
        closed = np.concatenate([y, y[:1]], axis=0)
        closed = np.concatenate([closed, closed[:, :1]], axis=1)
        for i in range(closed.shape[0]):
            ax.plot(closed[i, :, 0], closed[i, :, 1], **style, label=name if i == 0 else None)
        for j in range(closed.shape[1]):
            ax.plot(closed[:, j, 0], closed[:, j, 1], **style)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="upper right")
    ax.set_title(title)
    return _save(fig, path)


def error_map(y, err, title, path, norm=None):
    """Error over the workspace: points at their real positions, coloured by log10 error (figs. 10, 11)."""
    fig, ax = plt.subplots(figsize=(6.6, 5.6))
    le = _log_err(err)
    sc = ax.scatter(y[:, 0], y[:, 1], c=le, s=6, cmap="magma", norm=norm)
    fig.colorbar(sc, ax=ax, label="log10 |error| [m]")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title)
    return _save(fig, path)


def error_histograms(errors: dict[str, np.ndarray], title, path):
    """Histograms of log10 error, one per model (fig. 12)."""
    fig, ax = plt.subplots(figsize=(7.5, 4.2))
    allv = np.concatenate([_log_err(e) for e in errors.values()])
    bins = np.linspace(np.floor(allv.min()), np.ceil(allv.max()), 60)
    for name, e in errors.items():
        ax.hist(_log_err(e), bins=bins, alpha=0.6, label=f"{name} (mean {np.mean(e):.2e} m)")
    ax.set_xlabel("log10 |error| [m]")
    ax.set_ylabel("test configurations")
    ax.legend()
    ax.set_title(title)
    return _save(fig, path)


def convergence(residual_norms, title, path):
    """Newton residual (max |k1 + sigma^2 P - y|) against iteration."""
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    ax.semilogy(range(len(residual_norms)), residual_norms, "o-")
    ax.set_xlabel("Newton step (0 = linearized solution)")
    ax.set_ylabel("max residual [m]")
    ax.grid(True, which="both", alpha=0.3)
    ax.set_title(title)
    return _save(fig, path)


def shared_norm(*errs) -> Normalize:
    allv = np.concatenate([_log_err(np.ravel(e)) for e in errs])
    return Normalize(allv.min(), allv.max())


def uncertainty_map(y, std, y_train, title, path, far: float | None = None):
    """Predicted position error over the workspace: postures at their predicted positions, coloured by log10
    of the predicted position std, the measurements in black; spatial arms in two views (x-y and x-z).
    ``far``: the std above which a posture counts as far outside the measured region (a contour in the
    colour bar)."""
    y, y_train = np.asarray(y), np.asarray(y_train)
    views = [(0, 1)] if y.shape[1] == 2 else [(0, 1), (0, 2)]
    fig, axes = plt.subplots(1, len(views), figsize=(6.6 * len(views), 5.6), squeeze=False)
    le = _log_err(std)
    norm = Normalize(le.min(), le.max())
    order = np.argsort(le)  # the largest on top, where they show
    for ax, (a, b) in zip(axes[0], views):
        sc = ax.scatter(y[order, a], y[order, b], c=le[order], s=6, cmap="viridis", norm=norm)
        ax.scatter(y_train[:, a], y_train[:, b], s=10, c="k", marker="x", linewidths=0.8, label="measurements")
        ax.set_aspect("equal")
        ax.set_xlabel("xyz"[a] + " [m]")
        ax.set_ylabel("xyz"[b] + " [m]")
        ax.legend(loc="upper right")
    bar = fig.colorbar(sc, ax=list(axes[0]), label="log10 predicted position std [m]")
    if far is not None and far > 0:
        bar.ax.axhline(np.log10(far), color="r", lw=1.5)
    fig.suptitle(title)
    return _save(fig, path)


def drift_figure(change, sigma, threshold, profiles, title, path, unit_scale: float = 1e3, unit: str = "mm"):
    """``diffeocal drift --plot``: the position change between two calibrations over the sampled postures
    (histogram, with its standard deviation under no change beside it and the threshold), and the mean change
    over the range of each joint (``profiles``: ``[(name, bin edges, mean per bin)]``, the joints that explain
    the most first). ``change, sigma: (M,)`` metres (``sigma`` may be None)."""
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(12, 4.4))
    c = np.asarray(change) * unit_scale
    s = None if sigma is None else np.asarray(sigma)[np.isfinite(sigma)] * unit_scale
    # one range for both: an unchanged robot's changes sit well inside their std, which was cut off at max |c|
    top = max(float(c.max()), float(s.max()) if s is not None and s.size else 0.0, threshold * unit_scale, 1e-300)
    bins = np.linspace(0.0, top, 31)
    ax1.hist(c, bins=bins, color="tab:blue", alpha=0.75, label="|k1_b - k1_a|")
    if s is not None:
        ax1.hist(s, bins=bins, histtype="step", color="k", label="its std under no change (RMS length)")
    if threshold > 0:
        ax1.axvline(threshold * unit_scale, color="tab:red", ls="--", label="--threshold")
    ax1.set_xlabel(f"position change [{unit}]")
    ax1.set_ylabel("postures")
    ax1.legend(fontsize=8)
    for name, edges, means in profiles:
        e = np.asarray(edges, dtype=float)
        mid = 0.5 * (e[:-1] + e[1:])
        x = (mid - e[0]) / max(e[-1] - e[0], 1e-300)
        ax2.plot(x, np.asarray(means, dtype=float) * unit_scale, marker="o", label=name)
    ax2.set_xlabel("joint value, from its lowest to its highest sampled value")
    ax2.set_ylabel(f"mean position change [{unit}]")
    if profiles:
        ax2.legend(fontsize=8, ncol=2)
    else:  # (no joint profiles: a legend of nothing would warn)
        ax2.text(0.5, 0.5, "no joint profiles", ha="center", va="center", transform=ax2.transAxes)
    fig.suptitle(title)
    return _save(fig, path)
