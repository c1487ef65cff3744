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
    tau = np.asarray(part.data.tau)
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
