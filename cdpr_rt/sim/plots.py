"""Figures in the manner of the paper's Figs. 5-12, from a dict of arrays:
t (k,), q (k, dof), q_des (k, dof), e_norm (k,), tau_meas (k, n), tau_des (k, n), theta_hat (k, p), delta_hat (k,).
Used by the offline simulation, the `run` command and `cdpr-rt plot` on recordings.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def make_figures(series: dict, out_dir, prefix: str = "", title: str = "") -> list[Path]:
    """The PNGs of one run into ``out_dir`` (``<prefix>error_norm``, ``estimates``, ``xy_path``, ``tensions``;
    each where ``series`` has its arrays); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    t = np.asarray(series["t"])
    written = []

    def save(fig, name):
        p = out / f"{prefix}{name}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)

    if "e_norm" in series:
        fig, ax = plt.subplots(figsize=(6, 3.2))
        ax.plot(t, series["e_norm"], lw=1)
        ax.set_xlabel("Time [s]")
        ax.set_ylabel("||e|| [SI]")
        ax.set_title(f"{title} tracking error norm".strip())
        ax.grid(alpha=0.3)
        save(fig, "error_norm")
    if "theta_hat" in series and len(series["theta_hat"]):
        th = np.asarray(series["theta_hat"])
        fig, ax = plt.subplots(figsize=(6, 3.2))
        for i in range(th.shape[1]):
            ax.plot(t, th[:, i], label=f"theta_hat[{i}]")
        if "delta_hat" in series:
            ax.plot(t, series["delta_hat"], "k--", label="delta_hat")
        ax.set_xlabel("Time [s]")
        ax.set_ylabel("Parameter estimates")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        ax.set_title(f"{title} estimates".strip())
        save(fig, "estimates")
    if "q" in series and "q_des" in series:
        q, qd = np.asarray(series["q"]), np.asarray(series["q_des"])
        fig, ax = plt.subplots(figsize=(4.8, 4.4))
        ax.plot(qd[:, 0], qd[:, 1], "k--", lw=1, label="Desired trajectory")
        ax.plot(q[:, 0], q[:, 1], lw=1, label="Robot trajectory")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.axis("equal")
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
        ax.set_title(f"{title} path".strip())
        save(fig, "xy_path")
    if "tau_meas" in series:
        tau = np.asarray(series["tau_meas"])
        fig, ax = plt.subplots(figsize=(6, 3.2))
        for i in range(tau.shape[1]):
            ax.plot(t, tau[:, i], lw=1, label=f"tau{i + 1}")
        ax.set_xlabel("Time [s]")
        ax.set_ylabel("tau [N]")
        ax.legend(fontsize=7, ncol=4)
        ax.grid(alpha=0.3)
        ax.set_title(f"{title} cable tensions".strip())
        save(fig, "tensions")
    return written


def make_scenario_figures(rig, logs: dict, out_dir) -> list[Path]:
    """:func:`make_figures` of every scenario's log, and each variant against the nominal run (Sims 2-4)."""
    out = Path(out_dir)
    written = []
    for name, log in logs.items():
        written += make_figures(log, out, prefix=f"{name}_", title=f"{rig.name} {name}:")
    base = logs.get("nominal")
    if base is None:
        return written
    labels = {
        "pid": "PID inner loop (Sim 2)",
        "nonadaptive": "Non-adaptive FF (Sim 3)",
        "noise": "Noisy measurements (Sim 4)",
    }
    for name, label in labels.items():
        if name not in logs:
            continue
        other = logs[name]
        fig, axs = plt.subplots(1, 2, figsize=(10, 4.2))
        qd = base["q_des"]
        axs[0].plot(qd[:, 0], qd[:, 1], "k--", lw=1, label="Desired trajectory")
        axs[0].plot(base["q"][:, 0], base["q"][:, 1], lw=1, label="Proposed (Sim 1)")
        axs[0].plot(other["q"][:, 0], other["q"][:, 1], lw=1, label=label)
        axs[0].set_xlabel("x [m]")
        axs[0].set_ylabel("y [m]")
        axs[0].axis("equal")
        axs[0].legend(fontsize=8)
        axs[0].grid(alpha=0.3)
        axs[1].semilogy(base["t"], np.maximum(base["e_norm"], 1e-6), lw=1, label="Proposed (Sim 1)")
        axs[1].semilogy(other["t"], np.maximum(other["e_norm"], 1e-6), lw=1, label=label)
        axs[1].set_xlabel("Time [s]")
        axs[1].set_ylabel("||e||")
        axs[1].legend(fontsize=8)
        axs[1].grid(alpha=0.3)
        fig.suptitle(f"{rig.name}: {label} against Sim 1")
        p = out / f"compare_{name}.png"
        fig.tight_layout()
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written
