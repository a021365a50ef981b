"""Figures of flight results, in the style of the seed course report (seed 001).

For one flight, :func:`plot_flight` draws

1. the 3-D path flown against the reference (``{prefix}_path3d.png``),
2. position x, y, z against time, flown vs reference (``{prefix}_position.png``),
3. velocity x, y, z against time, flown vs reference (``{prefix}_velocity.png``),
4. the four rotor speed commands M1..M4 against time (``{prefix}_motors.png``).

For several flights of the same trajectory (e.g. PD against LQR), :func:`plot_comparison`
draws one 3-D path subplot per flight on shared, equal-scale axes
(``{name}_compare_path3d.png``) and the position error norm against time, one line per
flight (``{name}_compare_position_error.png``).

The input is duck-typed: any object with the attributes ``t_s`` (N,), ``position_m``
(N, 3), ``velocity_m_s`` (N, 3), ``ref_position_m`` (N, 3), ``ref_velocity_m_s`` (N, 3),
``rotor_speed_cmd_rad_s`` (N, 4), ``controller`` and ``trajectory`` (str). World frame z
up, metres, seconds. Reference arrays may hold NaN (a velocity-only reference has no
position, see :mod:`flightctl.core.types`); NaN samples are drawn as gaps.

Matplotlib is imported lazily inside the functions, so importing this module is cheap,
and no pyplot (global) state is used: figures are :class:`matplotlib.figure.Figure`
objects rendered by the Agg canvas and cleared after saving.
"""

from __future__ import annotations

import pathlib
import re
from collections.abc import Sequence
from typing import Any

from dataclasses import dataclass

import numpy as np

__all__ = ["FlightArrays", "plot_flight", "plot_comparison", "MAX_POINTS", "DPI"]

MAX_POINTS = 3000  # at most this many points per drawn line
DPI = 110

_AXES = ("x", "y", "z")
_FLOWN_STYLE = {"color": "tab:blue", "linewidth": 1.4}
_REF_STYLE = {"color": "black", "linestyle": "--", "linewidth": 1.1}
_MOTOR_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


# --------------------------------------------------------------------------- inputs


@dataclass
class FlightArrays:
    """The histories the figures draw, as a plain record (a flight log's, a demo's, a
    comparison worker's); :class:`flightctl.sim.runner.FlightResult` has the same attributes."""

    controller: str
    trajectory: str
    t_s: np.ndarray
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    ref_position_m: np.ndarray
    ref_velocity_m_s: np.ndarray
    rotor_speed_cmd_rad_s: np.ndarray


class _Flight:
    """The arrays of one result, validated and downsampled to at most ``MAX_POINTS``."""

    def __init__(self, result: Any, max_points: int = MAX_POINTS) -> None:
        t = np.asarray(result.t_s, dtype=float).reshape(-1)
        n = t.shape[0]
        self.controller = str(getattr(result, "controller", "?"))
        self.trajectory = str(getattr(result, "trajectory", "?"))
        arrays = {
            "position_m": 3,
            "velocity_m_s": 3,
            "ref_position_m": 3,
            "ref_velocity_m_s": 3,
            "rotor_speed_cmd_rad_s": 4,
        }
        idx = _downsample_index(n, max_points)
        self.t_s = t[idx]
        for attr, cols in arrays.items():
            a = np.asarray(getattr(result, attr), dtype=float)
            if a.size == 0 and n == 0:
                a = a.reshape(0, cols)
            if a.ndim != 2 or a.shape != (n, cols):
                raise ValueError(
                    f"result.{attr} has shape {a.shape}, expected ({n}, {cols}) "
                    f"to match t_s"
                )
            setattr(self, attr, a[idx])
        # Error computed on the downsampled samples (identical to downsampling the full
        # error); NaN where the reference position is not set.
        self.position_error_m = np.linalg.norm(self.position_m - self.ref_position_m, axis=1)

    @property
    def label(self) -> str:
        return f"{self.controller} / {self.trajectory}"

    @property
    def has_ref_position(self) -> bool:
        return bool(np.isfinite(self.ref_position_m).all(axis=1).any())


def _downsample_index(n: int, max_points: int) -> np.ndarray:
    """Evenly spaced sample indices, first and last kept, at most ``max_points``."""
    if n <= max_points:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, max_points).round().astype(np.int64))


_UNSAFE = re.compile(r"[^A-Za-z0-9._+-]+")


def _default_prefix(flight: _Flight) -> str:
    return _UNSAFE.sub("_", f"{flight.controller}_{flight.trajectory}").strip("_") or "flight"


# --------------------------------------------------------------------------- matplotlib


def _new_figure(figsize: tuple[float, float], **margins: float):
    """A pyplot-free figure with an Agg canvas attached.

    Fixed subplot margins (``left``, ``right``, ``bottom``, ``top``, ``wspace``,
    ``hspace``) are used instead of constrained layout, which roughly halves the
    rendering time and keeps the pixel size of every figure fixed.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize, dpi=DPI)
    FigureCanvasAgg(fig)
    if margins:
        fig.subplots_adjust(**margins)
    return fig


def _save(fig, path: pathlib.Path) -> pathlib.Path:
    try:
        fig.savefig(path, dpi=DPI, format="png")
    finally:
        fig.clear()  # drop artists now; no pyplot registry holds the figure
    return path


def _cube_limits(*point_sets: np.ndarray, min_extent_m: float = 0.2):
    """Per-axis limits of all finite points, small ranges widened about their centre.

    Returns ``(limits, extents)``; using ``extents`` as the box aspect gives equal scale
    on the three axes. An axis whose range is below ``max(min_extent_m, 10 % of the
    largest range)`` is widened so that a flat path does not squash the box.
    """
    pts = [p[np.isfinite(p).all(axis=1)] for p in point_sets if p.size]
    pts = [p for p in pts if len(p)]
    if pts:
        allp = np.concatenate(pts)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
    else:
        lo, hi = np.full(3, -0.5), np.full(3, 0.5)
    rng = hi - lo
    floor = max(min_extent_m, 0.1 * float(rng.max()))
    ext = np.maximum(rng, floor) * 1.05  # 5 % margin
    mid = 0.5 * (lo + hi)
    limits = [(m - e / 2, m + e / 2) for m, e in zip(mid, ext)]
    return limits, tuple(float(e) for e in ext)


def _draw_path3d(ax, flight: _Flight, limits, extents, *, title: str) -> None:
    p, r = flight.position_m, flight.ref_position_m
    if flight.has_ref_position:
        ax.plot(r[:, 0], r[:, 1], r[:, 2], label="reference", **_REF_STYLE)
    ax.plot(p[:, 0], p[:, 1], p[:, 2], label="flown", **_FLOWN_STYLE)
    finite = np.isfinite(p).all(axis=1)
    if finite.any():
        first = p[finite][0]
        last = p[finite][-1]
        ax.scatter(*first, color="tab:green", s=18, label="start", depthshade=False)
        ax.scatter(*last, color="tab:red", s=18, marker="x", label="end", depthshade=False)
    ax.set_xlim(*limits[0])
    ax.set_ylim(*limits[1])
    ax.set_zlim(*limits[2])
    ax.set_box_aspect(extents)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_zlabel("z [m]")
    ax.set_title(title if flight.has_ref_position else f"{title}\n(no position reference)")
    ax.legend(loc="upper left", fontsize="small")


def _plot_xyz(flight: _Flight, flown: np.ndarray, ref: np.ndarray, quantity: str, unit: str):
    fig = _new_figure((8.0, 7.0), left=0.11, right=0.97, bottom=0.08, top=0.93, hspace=0.12)
    axes = fig.subplots(3, 1, sharex=True)
    for k, ax in enumerate(axes):
        ref_set = bool(np.isfinite(ref[:, k]).any())
        ax.plot(flight.t_s, ref[:, k], label="reference" if ref_set else "reference (not set)",
                **_REF_STYLE)
        ax.plot(flight.t_s, flown[:, k], label="flown", **_FLOWN_STYLE)
        ax.set_ylabel(f"{quantity[0]}{_AXES[k]} [{unit}]")
        ax.grid(True, alpha=0.3)
        if k == 0 or not ref_set:  # legend on top; repeated where the reference is unset
            ax.legend(loc="upper right", fontsize="small")
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"{quantity.capitalize()}: {flight.controller} on {flight.trajectory}")
    return fig


# --------------------------------------------------------------------------- public API


def plot_flight(result: Any, out_dir, *, prefix: str | None = None) -> list[pathlib.Path]:
    """Write the four per-flight figures of ``result`` into ``out_dir`` as PNG.

    Files are ``{prefix}_path3d.png``, ``{prefix}_position.png``, ``{prefix}_velocity.png``
    and ``{prefix}_motors.png``; ``prefix`` defaults to ``f"{controller}_{trajectory}"``
    (characters unsafe in file names replaced by ``_``). ``out_dir`` is created with its
    parents. Returns the paths written, in that order.
    """
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the "3d" projection)

    flight = _Flight(result)
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    prefix = _default_prefix(flight) if prefix is None else prefix
    written: list[pathlib.Path] = []

    # (1) 3-D path
    fig = _new_figure((7.0, 6.0), left=0.02, right=0.95, bottom=0.04, top=0.92)
    ax = fig.add_subplot(projection="3d")
    limits, extents = _cube_limits(flight.position_m, flight.ref_position_m)
    _draw_path3d(ax, flight, limits, extents,
                 title=f"Path: {flight.controller} on {flight.trajectory}")
    written.append(_save(fig, out / f"{prefix}_path3d.png"))

    # (2) position, (3) velocity
    fig = _plot_xyz(flight, flight.position_m, flight.ref_position_m, "position", "m")
    written.append(_save(fig, out / f"{prefix}_position.png"))
    fig = _plot_xyz(flight, flight.velocity_m_s, flight.ref_velocity_m_s, "velocity", "m/s")
    written.append(_save(fig, out / f"{prefix}_velocity.png"))

    # (4) rotor speed commands
    fig = _new_figure((8.0, 4.5), left=0.11, right=0.97, bottom=0.12, top=0.91)
    ax = fig.add_subplot()
    for k in range(4):
        ax.plot(flight.t_s, flight.rotor_speed_cmd_rad_s[:, k], label=f"M{k + 1}",
                color=_MOTOR_COLOURS[k], linewidth=1.0)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("rotor speed command [rad/s]")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize="small", ncols=4)
    ax.set_title(f"Rotor speed commands: {flight.controller} on {flight.trajectory}")
    written.append(_save(fig, out / f"{prefix}_motors.png"))
    return written


def plot_comparison(results: Sequence[Any], out_dir, *, name: str) -> list[pathlib.Path]:
    """Write side-by-side comparison figures of several flights into ``out_dir``.

    ``{name}_compare_path3d.png`` has one 3-D subplot per flight (flown vs reference), all
    on the same equal-scale limits so they are directly comparable;
    ``{name}_compare_position_error.png`` overlays ``|position - ref_position|`` against
    time, one line per flight (gaps where the position reference is NaN). Returns the
    paths written, in that order.
    """
    import mpl_toolkits.mplot3d  # noqa: F401  (registers the "3d" projection)

    flights = [_Flight(r) for r in results]
    if not flights:
        raise ValueError("plot_comparison needs at least one result")
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    trajectories = sorted({f.trajectory for f in flights})
    traj_text = ", ".join(trajectories)
    # Distinguish flights with identical controller names.
    labels = [f.controller for f in flights]
    if len(set(labels)) < len(labels):
        labels = [f"{lab} #{i + 1}" for i, lab in enumerate(labels)]
    if len(trajectories) > 1:
        labels = [f"{lab} ({f.trajectory})" for lab, f in zip(labels, flights)]
    written: list[pathlib.Path] = []

    # 3-D paths, one subplot per flight, shared limits.
    n = len(flights)
    ncols = min(n, 3)
    nrows = -(-n // ncols)
    fig = _new_figure((5.0 * ncols, 4.8 * nrows + 0.4), left=0.01, right=0.96, bottom=0.03,
                      top=1.0 - 0.8 / (4.8 * nrows + 0.4), wspace=0.12, hspace=0.15)
    limits, extents = _cube_limits(
        *[f.position_m for f in flights], *[f.ref_position_m for f in flights]
    )
    for i, (flight, label) in enumerate(zip(flights, labels)):
        ax = fig.add_subplot(nrows, ncols, i + 1, projection="3d")
        _draw_path3d(ax, flight, limits, extents, title=label)
    fig.suptitle(f"{name}: path flown vs reference on {traj_text}")
    written.append(_save(fig, out / f"{name}_compare_path3d.png"))

    # Position error norm against time.
    fig = _new_figure((8.0, 4.5), left=0.1, right=0.97, bottom=0.12, top=0.91)
    ax = fig.add_subplot()
    for flight, label in zip(flights, labels):
        err = flight.position_error_m
        if np.isfinite(err).any():
            rms = float(np.sqrt(np.nanmean(err**2)))
            text = f"{label} (RMS {rms:.3f} m)"
        else:
            text = f"{label} (no position reference)"
        ax.plot(flight.t_s, err, label=text, linewidth=1.2)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("position error |p - p_ref| [m]")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")
    ax.set_title(f"{name}: position error on {traj_text}")
    written.append(_save(fig, out / f"{name}_compare_position_error.png"))
    return written
