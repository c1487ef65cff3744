"""Figures of an identification (matplotlib, PNG): measured against predicted arm torques and
angles.

Each `*_figure` function returns a `matplotlib.figure.Figure` (no pyplot, no backend switch);
`torque_fit` and `angle_fit` save it as a PNG and return the path. The measurement is drawn
last (on top) as a thin black line over a wide, light line of the identified model, so both
stay visible where they agree; the right column shows the identified model's residual on its
own scale.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from .plots import save_png

MEASURED = dict(color="k", lw=1.0, zorder=3)
IDENTIFIED = dict(color="C0", lw=4.0, alpha=0.4, zorder=1, solid_capstyle="butt")
PRIOR = dict(color="C3", lw=1.0, ls="--", zorder=2)


def _save(fig: Figure, path) -> Path:
    return save_png(fig, path, dpi=110, bbox_inches="tight")


def _rms(e) -> float:
    return float(np.sqrt(np.mean(np.square(e))))


def torque_fit(prior, identified, part, tau_prior, tau_identified, path) -> Path:
    """`torque_fit_figure` saved as a PNG at `path` (prior and identified are the parameter
    sets; the figure needs only their torques)."""
    del prior, identified  # the predictions are passed in; kept for a stable signature
    return _save(torque_fit_figure(part, tau_prior, tau_identified), path)


def torque_fit_figure(part, tau_prior, tau_identified) -> Figure:
    """Per arm, left: the filtered torque the drives applied (part.tau (n, 4), N m) and the
    model's torque with the prior and the identified parameters (n, 4), on the samples the fit
    used (part.t_s (n,), s); right: identified - applied (mN m)."""
    tau = np.asarray(part.tau, dtype=float)
    tau_prior, tau_identified = (np.asarray(v, dtype=float) for v in (tau_prior, tau_identified))
    t = np.asarray(part.t_s, dtype=float)
    fig = Figure(figsize=(14, 9), layout="constrained")
    axs = fig.subplots(4, 2, sharex=True, squeeze=False, **_columns(2.2, 1))
    for i, (left, right) in enumerate(axs):
        rms_p = _rms(tau_prior[:, i] - tau[:, i])
        rms_i = _rms(tau_identified[:, i] - tau[:, i])
        left.plot(t, tau_identified[:, i], label="identified model", **IDENTIFIED)
        left.plot(t, tau_prior[:, i], label="prior model", **PRIOR)
        left.plot(t, tau[:, i], label="applied (commands at the drive's slope, filtered)",
                  **MEASURED)
        left.set_ylabel(f"arm {i + 1} torque (N m)")
        left.set_title(f"arm {i + 1}: RMS error prior {1e3 * rms_p:.1f} mN m, identified "
                       f"{1e3 * rms_i:.1f} mN m", fontsize=9, loc="left")
        right.plot(t, 1e3 * (tau_identified[:, i] - tau[:, i]), color="C0", lw=1.0)
        right.axhline(0.0, color="k", lw=0.6)
        right.set_ylabel("identified - applied (mN m)")
        for ax in (left, right):
            ax.grid(alpha=0.3)
    for ax in axs[-1]:
        ax.set_xlabel("time (s)")
    axs[0, 1].set_title("residual of the identified model, on its own scale", fontsize=9)
    fig.legend(*axs[0, 0].get_legend_handles_labels(), loc="outside lower center", ncol=3,
               fontsize=9, frameon=False)
    fig.suptitle(f"ragnar identify: arm torques of {Path(str(part.source)).name}")
    return fig


def _columns(*ratios) -> dict:
    """`subplots` keyword arguments for columns of the given relative widths."""
    return {"gridspec_kw": {"width_ratios": list(ratios)}}


def angle_fit(prediction, path, span_s: float = 3.0) -> Path:
    """`angle_fit_figure` saved as a PNG at `path`."""
    return _save(angle_fit_figure(prediction, span_s), path)


def angle_fit_figure(prediction, span_s: float = 3.0) -> Figure:
    """Per arm: the measured arm angle and the angles the prior and the identified model
    predict over windows (`design.identify.predicted_angles`, models in that order), left; the
    identified model's prediction error, right; on the first `span_s` of predicted cycles.
    The titles give each model's RMS error over the whole log."""
    t, meas = np.asarray(prediction.t_s, float), np.asarray(prediction.measured, float)
    prior, ident = (np.asarray(p, float) for p in prediction.predicted)
    show = t <= t[0] + span_s
    starts = np.concatenate([[False], np.diff(t) > 1.5 * np.median(np.diff(t))])
    fig = Figure(figsize=(14, 9.5), layout="constrained")
    axs = fig.subplots(4, 2, sharex=True, squeeze=False, **_columns(2.2, 1))

    def broken(y):  # a line per window: no segment joins one window's end to the next start
        y = np.asarray(y, float).copy()
        y[starts] = np.nan
        return y[show]

    for i, (left, right) in enumerate(axs):
        rms = [1e3 * _rms(p[:, i] - meas[:, i]) for p in (prior, ident)]
        left.plot(t[show], broken(1e3 * ident[:, i]), label="identified model", **IDENTIFIED)
        left.plot(t[show], broken(1e3 * prior[:, i]), label="prior model", **PRIOR)
        left.plot(t[show], 1e3 * meas[show, i], label="measured (encoder)", **MEASURED)
        left.set_ylabel(f"arm {i + 1} angle (mrad)")
        left.set_title(f"arm {i + 1}: RMS error over the log prior {rms[0]:.3f} mrad, "
                       f"identified {rms[1]:.3f} mrad", fontsize=9, loc="left")
        right.plot(t[show], broken(1e3 * (ident[:, i] - meas[:, i])), color="C0", lw=1.0)
        right.axhline(0.0, color="k", lw=0.6)
        right.set_ylabel("identified - measured (mrad)")
        for ax in (left, right):
            ax.grid(alpha=0.3)
    for ax in axs[-1]:
        ax.set_xlabel("time (s)")
    axs[0, 1].set_title("prediction error of the identified model, on its own scale", fontsize=9)
    fig.legend(*axs[0, 0].get_legend_handles_labels(), loc="outside lower center", ncol=3,
               fontsize=9, frameon=False)
    fig.suptitle(f"ragnar identify: arm angles predicted over {1e3 * prediction.window_s:.0f} ms "
                 f"windows, each from the measured state under the applied torques")
    return fig
