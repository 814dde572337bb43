"""Figures of a trajectory: the 3-D flight path with thrust plumes, and time histories.

Uses matplotlib's object API (`matplotlib.figure.Figure`, rendered by Agg): no pyplot state,
no window, safe in worker processes and without a display.

Plot axes: the inertial frame's first axis is up, so it is drawn as the plot's vertical z;
inertial axes 2 and 3 are the plot's horizontal x and y.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np
from matplotlib.figure import Figure

from .dynamics import dcm_inertial_from_body
from .layout import OMEGA, Q, R, T, V, Trajectory

if TYPE_CHECKING:
    from .problem import Problem

PLUME_FRACTION = 0.12  # length of a T_max plume line, as a fraction of the path's extent
MIN_BOX_FRACTION = 0.6  # each 3-D axis spans at least this fraction of the longest (same scale)
_UNIT = "[non-dimensional]"
_T_LABEL = "time t " + _UNIT


def plot_trajectory(traj: Trajectory, path: str | Path, problem: "Problem | None" = None,
                    title: str | None = None) -> Path:
    """Write a PNG of `traj` to `path`: 3-D path with plumes plus six time histories.

    With `problem`, the bounds (m_dry, T_min, T_max, delta_max) are drawn as dashed lines.
    Returns the path written.
    """
    path = Path(path)
    # a fixed grid, not layout="constrained": the constraint solver took ~40 % of the figure's
    # time (0.75 of 1.8 s in a `land` process), and this layout does not change
    fig = Figure(figsize=(17, 9.5), dpi=110)
    grid = fig.add_gridspec(3, 3, width_ratios=[1.7, 1, 1], left=0.02, right=0.99, bottom=0.06, top=0.89,
                            wspace=0.22, hspace=0.42)
    _path_panel(fig.add_subplot(grid[:, 0], projection="3d"), traj, problem)
    panels = [_mass_panel, _velocity_panel, _quaternion_panel, _rate_panel, _thrust_panel, _angle_panel]
    for i, draw in enumerate(panels):
        ax = fig.add_subplot(grid[i // 2, 1 + i % 2])
        draw(ax, traj, problem)
        ax.set_xlabel(_T_LABEL)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8, loc="best", ncol=2 if len(ax.get_lines()) > 4 else 1, framealpha=0.8)
    stats = _stats_line(traj)
    fig.suptitle(f"{title}\n{stats}" if title else stats, fontsize=13)
    fig.savefig(path, format="png")
    return path


def _stats_line(traj: Trajectory) -> str:
    m = traj.group("m")[0]
    return f"t_f = {traj.t_f:.4g},  m(0) = {m[0]:.4g},  m(t_f) = {m[-1]:.4g},  K = {traj.K} nodes"


# ---------------------------------------------------------------------------------------
# 3-D path
# ---------------------------------------------------------------------------------------

def _plot_xyz(v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inertial (up, 2, 3) rows -> plot (x, y, z) = (axis 2, axis 3, up)."""
    return v[1], v[2], v[0]


def plume_vectors(traj: Trajectory) -> np.ndarray:
    """The plume direction -C_{I<-B}(q_k) T_k at every node, inertial (3 x K), unscaled."""
    C = dcm_inertial_from_body(traj.z[Q].T)  # (K, 3, 3)
    thrust_inertial = np.einsum("kij,kj->ik", C, traj.z[T].T)
    return -thrust_inertial


def _path_panel(ax, traj: Trajectory, problem: "Problem | None") -> None:
    r = traj.z[R]
    extent = max(float(np.ptp(r, axis=1).max()), 1e-6)
    plume = plume_vectors(traj)
    t_ref = problem.T_max if problem is not None else float(np.linalg.norm(plume, axis=0).max())
    plume = plume * (PLUME_FRACTION * extent / max(t_ref, 1e-12))
    x, y, z = _plot_xyz(r)
    ax.plot(x, y, np.zeros_like(z), color="0.6", ls="--", lw=1, label="ground track")
    ax.plot(x, y, z, color="tab:blue", lw=2, marker="o", ms=3, label="path (nodes)")
    ax.quiver(x, y, z, *_plot_xyz(plume), color="tab:red", arrow_length_ratio=0.0, lw=1.5,
              label="plume, -thrust (scaled)")
    ax.scatter([x[0]], [y[0]], [z[0]], color="tab:green", s=50, depthshade=False, label="start")
    ax.scatter([0], [0], [0], color="k", marker="x", s=60, depthshade=False, label="landing site")
    _equal_box(ax, np.hstack([r, r + plume, np.zeros((3, 1))]))
    _ground(ax)
    if problem is not None and problem.glideslope_deg is not None:
        _glideslope_cone(ax, problem.glideslope_deg, float(r[0].max()))
        ax.legend(fontsize=8, loc="upper left")
    ax.set_xlabel("r, axis 2 " + _UNIT)
    ax.set_ylabel("r, axis 3 " + _UNIT)
    ax.set_zlabel("r, axis 1 = up " + _UNIT)
    ax.set_title("Flight path (inertial frame), thrust plumes at the nodes")
    ax.legend(fontsize=8, loc="upper left")


def _equal_box(ax, pts: np.ndarray) -> None:
    """Limits and box aspect so one unit has the same length on all three plot axes; a thin
    axis is widened (about its centre) to MIN_BOX_FRACTION of the longest so it stays legible."""
    lo, hi = pts.min(axis=1), pts.max(axis=1)
    span = 1.1 * max(float((hi - lo).max()), 1e-6)
    half = np.maximum(1.1 * (hi - lo), MIN_BOX_FRACTION * span) / 2
    lo, hi = (lo + hi) / 2 - half, (lo + hi) / 2 + half
    (x0, y0, z0), (x1, y1, z1) = _plot_xyz(lo), _plot_xyz(hi)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_zlim(z0, z1)
    ax.set_box_aspect((x1 - x0, y1 - y0, z1 - z0))
    ax.locator_params(nbins=5)


def _glideslope_cone(ax, glideslope_deg: float, height: float) -> None:
    """The glide-slope cone over the pad (the vehicle stays inside it, above its surface),
    drawn up to the path's height or to where it leaves the plot's box."""
    tan_g = math.tan(math.radians(glideslope_deg))
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    box_radius = min(abs(x0), abs(x1), abs(y0), abs(y1))
    top = min(height, box_radius * tan_g) if box_radius > 0 else height
    angle, up = np.meshgrid(np.linspace(0, 2 * np.pi, 40), np.linspace(0, top, 6))
    x, y = up / tan_g * np.cos(angle), up / tan_g * np.sin(angle)
    ax.plot_surface(x, y, up, color="tab:orange", alpha=0.25, shade=False)
    ax.plot([], [], color="tab:orange", lw=4, alpha=0.5, label=f"glide-slope cone, {glideslope_deg:g} deg")


def _ground(ax) -> None:
    """The ground plane, up = 0 (the optimizer keeps the nodes at or above it)."""
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    gx, gy = np.meshgrid([x0, x1], [y0, y1])
    ax.plot_surface(gx, gy, np.zeros_like(gx), color="tab:brown", alpha=0.12, shade=False)


# ---------------------------------------------------------------------------------------
# time histories
# ---------------------------------------------------------------------------------------

def _series(ax, t: np.ndarray, rows: np.ndarray, labels: Sequence[str], norm_label: str | None = None) -> None:
    for row, label in zip(rows, labels):
        ax.plot(t, row, marker=".", ms=4, lw=1.2, label=label)
    if norm_label is not None:
        ax.plot(t, np.linalg.norm(rows, axis=0), color="k", lw=1.8, label=norm_label)


def _bound(ax, value: float, label: str, color: str = "tab:gray") -> None:
    ax.axhline(value, color=color, ls="--", lw=1.2, label=label)


def _mass_panel(ax, traj: Trajectory, problem: "Problem | None") -> None:
    _series(ax, traj.times, traj.group("m"), ["m"])
    if problem is not None:
        _bound(ax, problem.m_dry, f"m_dry = {problem.m_dry:.3g}")
    ax.set_ylabel("mass m " + _UNIT)
    ax.set_title("Mass")


def _velocity_panel(ax, traj: Trajectory, problem: "Problem | None") -> None:
    _series(ax, traj.times, traj.z[V], ["v_1 (up)", "v_2", "v_3"], norm_label="|v|")
    ax.set_ylabel("velocity, inertial " + _UNIT)
    ax.set_title("Velocity")


def _quaternion_panel(ax, traj: Trajectory, problem: "Problem | None") -> None:
    _series(ax, traj.times, traj.z[Q], ["q_0 (scalar)", "q_1", "q_2", "q_3"])
    ax.set_ylabel(r"attitude $q_{B\leftarrow I}$ [-]")
    ax.set_title("Attitude quaternion")


def _rate_panel(ax, traj: Trajectory, problem: "Problem | None") -> None:
    _series(ax, traj.times, np.rad2deg(traj.z[OMEGA]), ["ω_1", "ω_2", "ω_3"])
    if problem is not None and problem.omega_max_deg is not None:
        ax.plot(traj.times, np.rad2deg(np.linalg.norm(traj.z[OMEGA], axis=0)), color="k", lw=1.5, label="|ω|")
        _bound(ax, problem.omega_max_deg, f"ω_max = {problem.omega_max_deg:.3g} deg / unit", "tab:red")
    ax.set_ylabel("angular rate, body [deg / unit time]")
    ax.set_title("Angular rate")


def _thrust_panel(ax, traj: Trajectory, problem: "Problem | None") -> None:
    _series(ax, traj.times, traj.z[T], ["T_1 (body axis)", "T_2", "T_3"], norm_label="|T|")
    if problem is not None:
        _bound(ax, problem.T_min, f"T_min = {problem.T_min:.3g}", "tab:purple")
        _bound(ax, problem.T_max, f"T_max = {problem.T_max:.3g}", "tab:red")
    ax.set_ylabel("thrust, body frame " + _UNIT)
    ax.set_title("Thrust (first-order hold between nodes)")


def thrust_angles_deg(traj: Trajectory) -> tuple[np.ndarray, np.ndarray]:
    """Gimbal angle (thrust vs body e1) and tilt (body e1 vs up) at each node [deg]."""
    thrust = traj.z[T]
    gimbal = np.degrees(np.arccos(np.clip(thrust[0] / np.maximum(np.linalg.norm(thrust, axis=0), 1e-12), -1, 1)))
    body_axis_up = dcm_inertial_from_body(traj.z[Q].T)[:, 0, 0]  # up component of body e1
    tilt = np.degrees(np.arccos(np.clip(body_axis_up, -1, 1)))
    return gimbal, tilt


def _angle_panel(ax, traj: Trajectory, problem: "Problem | None") -> None:
    gimbal, tilt = thrust_angles_deg(traj)
    ax.plot(traj.times, gimbal, marker=".", ms=4, lw=1.2, label="gimbal δ (thrust vs body e1)")
    ax.plot(traj.times, tilt, marker=".", ms=4, lw=1.2, label="tilt (body e1 vs up)")
    if problem is not None:
        _bound(ax, problem.delta_max_deg, f"δ_max = {problem.delta_max_deg:.3g} deg", "tab:red")
        if problem.tilt_max_deg is not None:
            _bound(ax, problem.tilt_max_deg, f"tilt_max = {problem.tilt_max_deg:.3g} deg", "tab:orange")
    ax.set_ylabel("angle [deg]")
    ax.set_title("Gimbal and tilt angles")


# ---------------------------------------------------------------------------------------
# many trajectories at once (the paper's "numerical optimizer" panels)
# ---------------------------------------------------------------------------------------

_COMPONENT_PANELS: tuple[tuple[str, int, str], ...] = (
    ("m", 13, "mass m"), ("v", 3, "v_up"), ("v", 4, "v_2"), ("v", 5, "v_3"),
    ("q", 6, "q_0"), ("q", 7, "q_1"), ("q", 8, "q_2"), ("q", 9, "q_3"),
    ("omega", 10, "omega_1 [rad/s]"), ("omega", 11, "omega_2 [rad/s]"), ("omega", 12, "omega_3 [rad/s]"),
    ("T", -1, "|T|"), ("T", 14, "T_1 (body)"), ("T", 15, "T_2 (body)"), ("T", 16, "T_3 (body)"))


@dataclass(frozen=True)
class Curves:
    """A trajectory for plotting only: z (17, K) may hold NaN (rows a partial model, such as
    the 3-DoF drag model, does not define), which matplotlib draws as gaps."""

    z: np.ndarray
    t_f: float

    @property
    def times(self) -> np.ndarray:
        return np.linspace(0.0, float(self.t_f), self.z.shape[1])


def plot_trajectories(trajs: Sequence[Trajectory], path: str | Path, title: str | None = None,
                      references: Sequence[Trajectory] = (), label: str = "trajectories",
                      reference_label: str = "numerical optimizer") -> Path:
    """Overlay many trajectories: 3-D positions, and mass, velocity, quaternion, angular
    velocity and thrust components over time, one colour per trajectory. `references` (e.g.
    the optimizer's solutions of the same problems) are drawn as thin black dashed lines."""
    path = Path(path)
    fig = Figure(figsize=(19, 10), dpi=100, layout="constrained")
    grid = fig.add_gridspec(4, 6, width_ratios=[1.2, 1.2, 1, 1, 1, 1])
    ax3 = fig.add_subplot(grid[:, 0:2], projection="3d")
    axes = [fig.add_subplot(grid[i // 4, 2 + i % 4]) for i in range(len(_COMPONENT_PANELS))]
    colors = _colormap(len(trajs))
    points = []
    for ref in references:
        z, t = ref.z, ref.times
        ax3.plot(*_plot_xyz(z[R]), color="k", lw=0.7, ls="--", alpha=0.7)
        points.append(z[R])
        for ax, (_, row, _) in zip(axes, _COMPONENT_PANELS):
            ax.plot(t, np.linalg.norm(z[T], axis=0) if row < 0 else z[row], color="k", lw=0.7, ls="--", alpha=0.7)
    for traj, color in zip(trajs, colors):
        z, t = traj.z, traj.times
        x, y, up = _plot_xyz(z[R])
        ax3.plot(x, y, up, color=color, lw=0.9, alpha=0.8)
        ax3.scatter(x[0], y[0], up[0], color=color, s=8)
        points.append(z[R])
        for ax, (_, row, _) in zip(axes, _COMPONENT_PANELS):
            values = np.linalg.norm(z[T], axis=0) if row < 0 else z[row]
            ax.plot(t, values, color=color, lw=0.8, alpha=0.75)
    if points:
        _equal_box(ax3, np.hstack(points + [np.zeros((3, 1))]))
    _ground(ax3)
    ax3.set_xlabel("r_2"), ax3.set_ylabel("r_3"), ax3.set_zlabel("r_up")
    ax3.set_title("position")
    for ax, (_, _, panel) in zip(axes, _COMPONENT_PANELS):
        ax.set_title(panel, fontsize=10)
        ax.grid(True, alpha=0.3)
        ax.tick_params(labelsize=8)
    for ax in axes[-4:]:
        ax.set_xlabel(_T_LABEL, fontsize=8)
    heading = f"{len(trajs)} {label}"
    if references:
        heading += f" (colour) vs {len(references)} {reference_label} (black dashed)"
    fig.suptitle(f"{title}: {heading}" if title else heading, fontsize=13)
    fig.savefig(path, format="png")
    return path


def _colormap(n: int):
    from matplotlib import colormaps

    cmap = colormaps["viridis"]
    return [cmap(i / max(n - 1, 1)) for i in range(n)]
