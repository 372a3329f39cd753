"""``haptic reproduce``: the paper's Figs. 2, 3 and 4 from its three simulations (Sect. 5.1)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from importlib import resources
from pathlib import Path

import numpy as np

from haptic.config import load
from haptic.errors import UserError
from haptic.output import write_csv
from haptic.scenario import offline_scenario
from sim_device.closed_loop import COLUMNS, RunResult, run

FIGURES = (
    ("fig2", "paper_static.toml", "Fig. 2: approaching a static obstacle"),
    ("fig3", "paper_moving_0.2.toml", "Fig. 3: approaching a moving obstacle at 0.2 m/s"),
    ("fig4", "paper_moving_0.5.toml", "Fig. 4: approaching a moving obstacle at 0.5 m/s"),
)


def scenario_path(name: str) -> Path:
    """Path of a scenario shipped with the package (also under ``examples/scenarios``)."""
    return Path(str(resources.files("haptic") / "scenarios" / name))


def forward_components(result: RunResult, yaw_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Body-x (toward the obstacle) components of ``v_ref`` and ``v*``, m/s."""
    c = COLUMNS.index
    yaw = math.radians(yaw_deg)
    fwd = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    tr = result.trace
    v_ref = tr[:, c("vref_x") : c("vref_z") + 1] @ fwd
    v_star = tr[:, c("vstar_x") : c("vstar_z") + 1] @ fwd
    return v_ref, v_star


def plot_run(result: RunResult, yaw_deg: float, d_sf: float, title: str, png: Path) -> None:
    """Three stacked panels like the paper's figures: distance, set points, energies."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = COLUMNS.index
    tr = result.trace
    t = tr[:, c("t")]
    v_ref, v_star = forward_components(result, yaw_deg)
    fig, ax = plt.subplots(3, 1, figsize=(7.5, 8.0), sharex=True)
    ax[0].plot(t, tr[:, c("clearance")], label="distance to obstacle")
    ax[0].axhline(d_sf, color="tab:red", ls="--", lw=1, label=r"$d_{sf}$")
    ax[0].axhline(
        (math.sqrt(2) - 1) * d_sf,
        color="tab:gray",
        ls=":",
        lw=1,
        label=r"$(\sqrt{2}-1)\,d_{sf}$ (Lemma 2)",
    )
    ax[0].set_ylabel("distance [m]")
    ax[0].set_ylim(bottom=0.0)
    ax[1].plot(t, v_ref, label=r"user set point $v_{ref}$")
    ax[1].plot(t, v_star, label=r"modulated set point $v^*_{ref}$")
    ax[1].axhline(0.0, color="k", lw=0.5)
    ax[1].set_ylabel("velocity toward obstacle [m/s]")
    ax[2].plot(t, tr[:, c("E_p")], label=r"$E_p$")
    ax[2].plot(t, tr[:, c("E_k_hat")], label=r"$\hat E_k$")
    ax[2].plot(t, tr[:, c("E_d")], label=r"$E_d$", ls="--")
    ax[2].set_ylabel("energy [J]")
    ax[2].set_xlabel("time [s]")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(loc="best", fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)


def reproduce(out_dir: Path) -> Iterator[str]:
    """Run the three paper simulations, write ``figN.csv`` and ``figN.png``; yields a line each."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise UserError(
            "haptic reproduce needs matplotlib for the figures: pip install 'ebsm-haptics[plot]'"
        ) from None
    for stem, file, title in FIGURES:
        cfg = load(scenario_path(file))
        result = run(offline_scenario(cfg))
        write_csv(out_dir / f"{stem}.csv", COLUMNS, result.trace)
        plot_run(result, cfg.vehicle.yaw_deg, cfg.ebsm.d_sf, title, out_dir / f"{stem}.png")
        s = result.summary
        yield (
            f"{out_dir / stem}.png: {title}; min distance {s['min_distance']:.4f} m, "
            f"collision {'YES' if s['collision'] else 'no'}"
        )
