"""Figure of an identification (matplotlib, PNG): measured against predicted arm torques."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.figure import Figure


def torque_fit(prior, identified, part, tau_prior, tau_identified, path) -> Path:
    """Per arm: the filtered torque the drives applied (measured) and the model's torque with the prior and
    with the identified parameters, on the samples the fit used (N m against s)."""
    del prior, identified  # the predictions are passed in; kept for a stable signature
    fig = Figure(figsize=(12, 8), layout="constrained")
    axs = fig.subplots(4, 1, sharex=True, squeeze=False)[:, 0]
    tau = np.asarray(part.tau)
    t = part.t_s
    for i, ax in enumerate(axs):
        rms_p = np.sqrt(np.mean((tau[:, i] - tau_prior[:, i]) ** 2))
        rms_i = np.sqrt(np.mean((tau[:, i] - tau_identified[:, i]) ** 2))
        ax.plot(t, tau[:, i], "k-", lw=1.2, label="applied (commands at the drive's slope, filtered)")
        ax.plot(t, tau_prior[:, i], "C3--", lw=1, label=f"prior (RMS {1e3 * rms_p:.1f} mN m)")
        ax.plot(t, tau_identified[:, i], "C0-", lw=1,
                label=f"identified (RMS {1e3 * rms_i:.1f} mN m)")
        ax.set_ylabel(f"arm {i + 1} N m")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel("t (s)")
    fig.suptitle(f"ragnar identify: {Path(part.source).name}")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return Path(path)


def angle_fit(prediction, path, span_s: float = 3.0) -> Path:
    """Per arm: the measured arm angle and the angles the prior and the identified model
    predict over windows (`design.identify.predicted_angles`, models in that order), left; the
    prediction errors, right; on the first `span_s` of predicted cycles. The legend gives each
    model's RMS error over the whole log."""
    t, meas = prediction.t_s, prediction.measured
    prior, ident = prediction.predicted
    show = t <= t[0] + span_s
    starts = np.concatenate([[False], np.diff(t) > 1.5 * np.median(np.diff(t))])
    fig = Figure(figsize=(14, 9), layout="constrained")
    axs = fig.subplots(4, 2, sharex=True, squeeze=False)

    def broken(y):  # a line per window: no segment joins one window's end to the next start
        y = np.asarray(y, float).copy()
        y[starts] = np.nan
        return y[show]

    for i in range(4):
        left, right = axs[i]
        rms = [1e3 * np.sqrt(np.mean((p[:, i] - meas[:, i]) ** 2)) for p in (prior, ident)]
        left.plot(t[show], 1e3 * meas[show, i], "k-", lw=1.2, label="measured (encoder)")
        for p, style, name, r in ((prior, "C3--", "prior", rms[0]),
                                  (ident, "C0-", "identified", rms[1])):
            left.plot(t[show], broken(1e3 * p[:, i]), style, lw=1, label=name)
            right.plot(t[show], broken(1e3 * (p[:, i] - meas[:, i])), style, lw=1,
                       label=f"{name} (RMS {r:.3f} mrad over the log)")
        left.set_ylabel(f"arm {i + 1} angle mrad")
        right.set_ylabel("predicted - measured mrad")
        for ax in (left, right):
            ax.legend(loc="upper right", fontsize=8)
            ax.grid(alpha=0.3)
    for ax in axs[-1]:
        ax.set_xlabel("t (s)")
    fig.suptitle(f"ragnar identify: arm angles predicted over {1e3 * prediction.window_s:.0f} ms "
                 f"windows, each from the measured state under the applied torques")
    fig.savefig(path, dpi=110, bbox_inches="tight")
    return Path(path)
