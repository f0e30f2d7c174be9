"""Matplotlib figures: tracking trajectories, learning curves, the preview-horizon sweep (paper Fig. 7)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .plants import Plant
from .simulate import Trajectory


def _pyplot() -> Any:
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "module://matplotlib_inline.backend_inline"):
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_tracking(trajectories: Mapping[str, Trajectory], plant: Plant, ax: Any = None, S: Any = None) -> Any:
    """Tip x-position of each controller against the reference point over time.

    Parameters
    ----------
    trajectories : mapping name -> Trajectory
        Rollouts on the same reference.
    plant : Plant
    ax : matplotlib Axes, optional
    S : array_like [n, p], optional
        Reference-to-state map (cart position by default).

    Returns
    -------
    matplotlib Axes
    """
    plt = _pyplot()
    ax = plt.gca() if ax is None else ax
    first = next(iter(trajectories.values()))
    S = np.eye(plant.n, first.r.shape[1]) if S is None else np.asarray(S)
    ref_x = first.r @ (S.T @ plant.tracking_output)
    ax.plot(first.time[:-1], ref_x, color="k", lw=2.5, label="reference")
    for name, traj in trajectories.items():
        ax.plot(traj.time, plant.tip(traj.x)[:, 0], lw=1.3, label=f"{name} (avg cost {traj.average_cost:.3f})")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("tip x-position (m)")
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    return ax


def plot_inputs(trajectories: Mapping[str, Trajectory], ax: Any = None, u_max: float | None = None) -> Any:
    """Applied input ``u_k`` (first input) of each controller over time, the input effort.

    Parameters
    ----------
    trajectories : mapping name -> Trajectory
        Rollouts on the same reference.
    ax : matplotlib Axes, optional
    u_max : float, optional
        Draws the saturation bounds ``±u_max``.

    Returns
    -------
    matplotlib Axes
    """
    plt = _pyplot()
    ax = plt.gca() if ax is None else ax
    for name, traj in trajectories.items():
        rms = float(np.sqrt(np.mean(traj.u[:, 0] ** 2)))
        ax.step(traj.time[:-1], traj.u[:, 0], where="post", lw=1.1, label=f"{name} (RMS {rms:.2f})")
    if u_max is not None:
        for bound in (-u_max, u_max):
            ax.axhline(bound, color="k", lw=0.8, ls="--")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("input u")
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    return ax


def plot_learning_curve(history: Sequence[Any], ax: Any = None, baseline: float | None = None,
                        baseline_label: str = "best LQ (evaluation)") -> Any:
    """Predicted and realised average stage cost per learning iteration.

    Parameters
    ----------
    history : sequence of IterationRecord
        :attr:`SelfTuningRegulator.history`.
    ax : matplotlib Axes, optional
    baseline : float, optional
        A horizontal reference line (e.g. the LQ tracker's evaluated cost).
    baseline_label : str
        Its legend entry.
    """
    from matplotlib.ticker import MaxNLocator

    plt = _pyplot()
    ax = plt.gca() if ax is None else ax
    it = np.array([h.iteration for h in history])
    ax.plot(it, [h.realised_cost for h in history], "o-", label="realised (3 s rollout)")
    ax.plot(it, [h.predicted_cost for h in history], "s--", label="predicted by the GP model")
    if baseline is not None:
        ax.axhline(baseline, color="k", ls=":", label=baseline_label)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("iteration (0 = random inputs)")
    ax.set_ylabel("average stage cost")
    ax.set_ylim(0, 1.05)
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    return ax


def plot_preview_sweep(Hr: Sequence[int], curves: Mapping[str, tuple[Sequence[float], Sequence[float]]],
                       ax: Any = None, points: Mapping[str, Sequence[Sequence[float]]] | None = None) -> Any:
    """Average stage cost against the preview horizon (Hall et al. 2011, Fig. 7).

    Parameters
    ----------
    Hr : sequence of int
    curves : mapping name -> (means, error bars)
    ax : matplotlib Axes, optional
    points : mapping name -> per-Hr sequences of individual results (e.g. one per seed), drawn as dots in
        the colour of the curve of the same name
    """
    plt = _pyplot()
    ax = plt.gca() if ax is None else ax
    for name, (mean, err) in curves.items():
        line = ax.errorbar(Hr, mean, yerr=err, marker="o", capsize=3, label=name)
        for h, values in zip(Hr, (points or {}).get(name, [])):
            ax.plot([h] * len(values), values, ".", color=line[0].get_color(), alpha=0.5)
    ax.set_xlabel("reference preview horizon $H_r$")
    ax.set_ylabel("average stage cost")
    ax.legend(loc="best", fontsize="small")
    ax.grid(alpha=0.3)
    return ax


def save_figure(fig: Any, path: str | Path) -> Path:
    """Save ``fig`` as a PNG (parent folders created) and close it."""
    plt = _pyplot()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120, bbox_inches="tight")
    plt.close(fig)
    return path
