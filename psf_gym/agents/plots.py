"""PNG plots of an evaluation, in the style of the paper's Figs. 4 and 5.

Figures are built with ``matplotlib.figure.Figure`` on the Agg canvas (no pyplot, no
display, safe in worker processes). Each function takes recorded
:class:`~psf_gym.agents.rollout.EpisodeTrace` data and writes one PNG.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure

from psf_gym.agents.rollout import EpisodeTrace, PSFSlice

_DPI = 110


def _save(fig: Figure, path: Path, **margins: float) -> Path:
    # Fixed margins: tight_layout costs more than drawing these figures.
    fig.subplots_adjust(**{"left": 0.1, "right": 0.97, "top": 0.93, "bottom": 0.1,
                           "hspace": 0.15, **margins})
    fig.savefig(path, dpi=_DPI)
    return path


def _link_label(names: tuple[str, ...], link: int) -> str:
    return names[link] if 0 <= link < len(names) else f"link {link}"


def plot_h_by_link(trace: EpisodeTrace, path: Path) -> Path:
    """Min h over the movable samples (top) and every sample's h coloured by link (bottom).

    Base samples are left out: they are never constraints (paper, Fig. 4's sample 18).
    """
    if trace.h is None:
        raise ValueError("the trace has no PSF values (evaluated without the safety wrapper)")
    movable = trace.sample_movable if trace.sample_movable is not None else np.ones(
        trace.h.shape[1], bool)
    h = trace.h[:, movable]
    links = trace.sample_link[movable]
    fig = Figure(figsize=(8, 5.5))
    top, bottom = fig.subplots(2, 1, sharex=True)
    hmin = h.min(axis=1)
    top.plot(trace.t, hmin, color="k", lw=1.5, label="min h over samples")
    top.axhline(0.0, color="r", lw=0.8, ls="--", zorder=0.5)
    arg = np.argmin(hmin)
    top.plot(trace.t[arg], hmin[arg], "o", color="tab:red",
             label=f"lowest: {hmin[arg]:.3g} at t={trace.t[arg]:.2f} s")
    top.set_ylabel("min h")
    top.set_title(f"filter {trace.mode}, seed {trace.seed}")
    top.legend(loc="upper right", fontsize=8)
    for link in np.unique(links):
        cols = np.flatnonzero(links == link)
        # One LineCollection per link: far cheaper to draw than a Line2D per sample.
        segs = np.stack([np.broadcast_to(trace.t, (cols.size, trace.t.size)), h[:, cols].T], -1)
        bottom.add_collection(LineCollection(
            segs, colors=f"C{int(link) % 10}", linewidths=0.8,
            label=_link_label(trace.link_names, int(link))))
    bottom.autoscale_view()
    bottom.axhline(0.0, color="r", lw=0.8, ls="--", zorder=0.5)
    bottom.set_xlabel("t [s]")
    bottom.set_ylabel("h at each sample")
    bottom.legend(loc="upper right", fontsize=7, ncol=2, title="grouped by link")
    return _save(fig, path)


def plot_ee_velocity(trace: EpisodeTrace, path: Path) -> Path:
    """Commanded ``J_ee v_nom`` versus filtered ``J_ee v_safe`` end-effector velocity [m/s]."""
    fig = Figure(figsize=(8, 5.5))
    axes = fig.subplots(3, 1, sharex=True)
    for k, (ax, name) in enumerate(zip(axes, "xyz", strict=True)):
        ax.plot(trace.t, trace.ee_vel_nominal[:, k], color="tab:gray", ls="--", lw=1.2,
                label="commanded J·v_nom")
        ax.plot(trace.t, trace.ee_vel_safe[:, k], color="tab:blue", lw=1.2,
                label="filtered J·v_safe")
        ax.set_ylabel(f"v_{name} [m/s]")
    axes[0].set_title(f"end-effector velocity, filter {trace.mode}, seed {trace.seed}")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    return _save(fig, path)


def plot_psf_slice(sl: PSFSlice, path: Path, title: str = "") -> Path:
    """Heatmap of h on the plane z = ``sl.z`` with the robot's samples projected onto it."""
    fig = Figure(figsize=(6.0, 5.2))
    ax = fig.subplots()
    im = ax.imshow(sl.h.T, origin="lower", extent=sl.extent, cmap="viridis", aspect="equal",
                   interpolation="nearest")
    x = np.linspace(sl.extent[0], sl.extent[1], sl.h.shape[0])
    y = np.linspace(sl.extent[2], sl.extent[3], sl.h.shape[1])
    if sl.h.max() > 0 and sl.h.min() <= 0:
        ax.contour(x, y, sl.h.T, levels=[1e-9], colors="w", linewidths=0.8)
    fig.colorbar(im, ax=ax, label="h (field and samples)")
    pts, mov = sl.points, sl.movable
    # Same colormap and norm as the field: a sample's colour is its own h value.
    ax.scatter(pts[mov, 0], pts[mov, 1], c=sl.values[mov], cmap="viridis", norm=im.norm, s=26,
               edgecolors="w", linewidths=0.8, label="robot samples (projected)")
    ax.scatter(pts[~mov, 0], pts[~mov, 1], marker="x", c="w", s=18, label="base samples")
    crit = int(np.argmin(np.where(mov, sl.values, np.inf)))
    ax.scatter(pts[crit, 0], pts[crit, 1], marker="*", c="r", s=120, label="lowest h")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or f"PSF slice z = {sl.z:.2f} m at t = {sl.t:.2f} s")
    ax.legend(loc="lower left", fontsize=7)
    return _save(fig, path, left=0.12, right=0.98, bottom=0.1)


def plot_compare(traces: dict[str, list[EpisodeTrace]], path: Path) -> Path:
    """Min h and true min distance over time, one line per filter setting (first episode)."""
    fig = Figure(figsize=(8, 5))
    ax_h, ax_d = fig.subplots(2, 1, sharex=True)
    colors = {"on": "tab:green", "off": "tab:red"}
    for mode, trs in traces.items():
        tr = trs[0]
        c = colors.get(mode, "tab:blue")
        if tr.h_min.size:
            ax_h.plot(tr.t, tr.h_min, color=c, label=f"filter {mode}")
        ax_d.plot(tr.t, tr.min_distance, color=c, label=f"filter {mode}")
    for ax in (ax_h, ax_d):
        ax.axhline(0.0, color="k", lw=0.8, ls="--", zorder=0.5)
        ax.legend(loc="upper right", fontsize=8)
    ax_h.set_ylabel("min h")
    ax_d.set_ylabel("true min distance [m]")
    ax_d.set_xlabel("t [s]")
    ax_h.set_title(f"filter on vs off, seed {next(iter(traces.values()))[0].seed}")
    return _save(fig, path)


def plot_evaluation(traces: dict[str, list[EpisodeTrace]], out: Path) -> list[Path]:
    """All plots of an evaluation (first episode of each mode) into ``out``; their paths."""
    out = Path(out)
    paths: list[Path] = []
    for mode, trs in traces.items():
        tr = trs[0]
        if tr.h is not None and tr.t.size:
            paths.append(plot_h_by_link(tr, out / f"h_by_link_filter-{mode}.png"))
        if tr.t.size:
            paths.append(plot_ee_velocity(tr, out / f"ee_velocity_filter-{mode}.png"))
        if tr.psf_slice is not None:
            paths.append(plot_psf_slice(tr.psf_slice, out / f"psf_slice_filter-{mode}.png"))
    if len(traces) > 1 and all(trs and trs[0].t.size for trs in traces.values()):
        paths.append(plot_compare(traces, out / "compare_filter.png"))
    return paths
