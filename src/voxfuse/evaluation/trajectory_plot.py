"""Pictures of camera trajectories: ``voxfuse track``'s ``DIR/trajectory.png`` and ``voxfuse
stream``'s ``RUN/stream_trajectory.png`` (the path, coloured by each frame's status), and ``voxfuse
eval-trajectory --plot`` (estimate against ground truth after the alignment, and the position error
over time).

Paths are drawn in two views: from above (the plane of the path's two main directions, or the
plane perpendicular to gravity when it is known) and from the side (the main direction against the
remaining one), in metres, with equal scales on both axes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: Colour of each frame status of ``voxfuse track`` and ``voxfuse stream`` (``given``: the capture's pose).
STATUS_COLOURS = {"tracked": "tab:green", "imu-only": "tab:orange", "lost": "tab:red", "given": "tab:purple"}


def view_axes(positions: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """Orthonormal rows ``[3, 3]``: the path's main direction, the second one, and the third (the
    view from above is rows 0-1, from the side rows 0 and 2). With ``up`` (a world vector, e.g.
    minus gravity) the third row is ``up`` and the first two the main directions across it. Example:
    points along x with a little y spread give rows close to +-x, +-y, +-z."""
    p = np.asarray(positions, np.float64)
    centred = p - p.mean(0)
    if up is None:
        _, _, vt = np.linalg.svd(centred, full_matrices=True)
        axes = vt
    else:
        u = np.asarray(up, np.float64) / np.linalg.norm(up)
        flat = centred - np.outer(centred @ u, u)
        _, _, vt = np.linalg.svd(flat, full_matrices=True)
        # the strongest direction across up: the first row of vt with a large part across u (their
        # squared parts across u sum to 2, so one exceeds 0.5; a path along up alone has no main one)
        first = next(r - (r @ u) * u for r in vt if np.linalg.norm(r - (r @ u) * u) > 0.5)
        first /= np.linalg.norm(first)
        axes = np.stack([first, np.cross(u, first), u])
    if np.linalg.det(axes) < 0:  # a right-handed view, so the side view is not mirrored
        axes[1] = -axes[1]
    return axes


def _path_panels(fig):
    """Two axes (from above, from the side) with equal scales; returns them."""
    top, side = fig.add_subplot(1, 3, 1), fig.add_subplot(1, 3, 2)
    for ax, title, ylabel in ((top, "from above", "second direction (m)"), (side, "from the side", "third direction (m)")):
        ax.set_title(title)
        ax.set_xlabel("main direction (m)")
        ax.set_ylabel(ylabel)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    return top, side


def _save(fig, path: Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=100)


def _figure():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt, plt.figure(figsize=(13, 4))


def plot_tracked_path(path: Path, positions: np.ndarray, status: list[str], times: np.ndarray,
                      up: np.ndarray | None = None, title: str = "") -> None:
    """The picture of ``voxfuse track`` and ``voxfuse stream``: camera centres ``[n, 3]`` (m)
    coloured by status (:data:`STATUS_COLOURS`), from above and from the side, and the distance
    between consecutive frames against time (a jump is where tracking failed)."""
    plt, fig = _figure()
    p = np.asarray(positions, np.float64)
    axes = view_axes(p, up)
    q = (p - p.mean(0)) @ axes.T
    status = np.asarray(status)
    top, side = _path_panels(fig)
    for ax, j in ((top, 1), (side, 2)):
        ax.plot(q[:, 0], q[:, j], color="0.7", lw=0.8, zorder=1)
        for name, colour in STATUS_COLOURS.items():
            k = status == name
            if k.any():
                ax.scatter(q[k, 0], q[k, j], s=6, color=colour, label=f"{name} ({int(k.sum())})", zorder=2)
        ax.scatter(q[:1, 0], q[:1, j], s=40, marker="*", color="k", label="first frame", zorder=3)
    top.legend(fontsize=8, loc="best")
    steps = fig.add_subplot(1, 3, 3)
    t = np.asarray(times, np.float64)
    steps.plot(t[1:], 100.0 * np.linalg.norm(np.diff(p, axis=0), axis=1), lw=0.8, color="tab:blue")
    steps.set_xlabel("time (s)")
    steps.set_ylabel("camera motion since the previous frame (cm)")
    steps.grid(alpha=0.3)
    fig.suptitle(title)
    _save(fig, path)
    plt.close(fig)


def plot_trajectory_errors(path: Path, times: np.ndarray, gt_positions: np.ndarray, est_positions: np.ndarray,
                           title: str = "") -> None:
    """``voxfuse eval-trajectory --plot``: the ground-truth and the aligned estimated camera centres
    ``[n, 3]`` (m, associated pairs) from above and from the side, and the position error
    ``|p_est - p_gt|`` (cm) against time."""
    plt, fig = _figure()
    g, e = np.asarray(gt_positions, np.float64), np.asarray(est_positions, np.float64)
    axes = view_axes(g)
    centre = g.mean(0)
    qg, qe = (g - centre) @ axes.T, (e - centre) @ axes.T
    top, side = _path_panels(fig)
    for ax, j in ((top, 1), (side, 2)):
        ax.plot(qg[:, 0], qg[:, j], color="k", lw=1.2, label="ground truth")
        ax.plot(qe[:, 0], qe[:, j], color="tab:blue", lw=1.0, label="estimate (aligned)")
    top.legend(fontsize=8, loc="best")
    err = fig.add_subplot(1, 3, 3)
    err.plot(np.asarray(times, np.float64), 100.0 * np.linalg.norm(e - g, axis=1), lw=0.8, color="tab:red")
    err.set_xlabel("time (s)")
    err.set_ylabel("position error after alignment (cm)")
    err.grid(alpha=0.3)
    fig.suptitle(title)
    _save(fig, path)
    plt.close(fig)
