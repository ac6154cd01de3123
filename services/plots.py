"""Figures in the style of the paper (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from dkb_common.paper_sim import PaperSimResult


def plot_paper_sim(result: PaperSimResult, path: Path) -> None:
    """Fig. 6/7 style: input, set point and velocity, and the distance with the d_sf line."""
    c = result.config
    fig, (ax_v, ax_d) = plt.subplots(2, 1, figsize=(7.0, 5.5), sharex=True)
    ax_v.plot(result.t_s, result.input_m_s, "r--", label="pilot input $k_1 f_{user}$")
    ax_v.plot(result.t_s, result.setpoint_m_s, "b-", label="set point $v_{ref}$ (eq. 7)")
    ax_v.plot(result.t_s, result.velocity_m_s, "g:", lw=2.0, label="velocity $v$")
    t_a = result.boundary_active_s
    ax_v.axvline(t_a, color="0.5", lw=0.8)
    ax_v.annotate(f"boundary active {t_a:.2f} s", (t_a, c.v_input_m_s * 0.5),
                  xytext=(5, 0), textcoords="offset points", fontsize=8)
    ax_v.set_ylabel("velocity (m/s)")
    ax_v.set_ylim(-0.02, max(c.v_max, c.v_input_m_s) * 1.15)
    ax_v.legend(loc="upper right", fontsize=8)
    ax_v.grid(True, alpha=0.3)
    ax_d.plot(result.t_s, result.distance_m, "k-", label="distance $\\lambda$")
    ax_d.axhline(c.d_sf, color="r", lw=1.0, label=f"$d_{{sf}}$ = {c.d_sf} m")
    ax_d.axhline(c.d_sf + c.d_th, color="0.6", lw=0.8, ls="--",
                 label=f"$d_{{sf}} + d_{{th}}$ = {c.d_sf + c.d_th:g} m")
    ax_d.set_xlabel("time (s)")
    ax_d.set_ylabel("distance to wall (m)")
    ax_d.set_ylim(0.0, c.lambda0_m * 1.1)
    ax_d.legend(loc="upper right", fontsize=8)
    ax_d.grid(True, alpha=0.3)
    fig.suptitle(
        f"Constant input {c.v_input_m_s} m/s towards a wall ({c.mode} mode): "
        f"$v_{{max}}$={c.v_max}, $d_{{th}}$={c.d_th:g}, $d_{{sf}}$={c.d_sf}, "
        f"$\\lambda(0)$={c.lambda0_m:g}",
        fontsize=9,
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
