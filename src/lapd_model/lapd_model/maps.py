"""Operating-window maps of the coupled steady state (paper Eqs. 3 and 6).

A process engineer's first look at the model: over the actuator box U
(laser power on x, scanning speed on y) the maps show the steady layer
height H_ss [mm] and melt-pool temperature T_ss [K] that each constant
input pair settles to, with

* the tightened box V of Eq. (19) (U shrunk about its centre, NOTES.md)
  drawn as a rectangle;
* the region where the model's aspect-ratio guard is active (the raw ratio
  ``1 + (D q + E) v`` is below ``params.min_aspect_ratio`` and is floored,
  see :mod:`lapd_model.model`) hatched and labelled "model guard active":
  the model is not trustworthy there;
* on the temperature map, the melting isotherm T_ss = T_m (below it no
  powder is caught and H_ss = 0).

:func:`write_operating_window_maps` writes one PNG per quantity, a combined
side-by-side ``operating_window.png`` and ``operating_window.json`` with the
grid ranges and the extremes of H_ss and T_ss inside V.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from lapd_model.model import InputBox
from lapd_model.parameters import ModelParameters
from lapd_model.steady_state import coupled_steady_state

#: File names written by :func:`write_operating_window_maps`.
HEIGHT_MAP = "operating_window_height.png"
TEMPERATURE_MAP = "operating_window_temperature.png"
COMBINED_MAP = "operating_window.png"
SUMMARY_JSON = "operating_window.json"

_GUARD_LABEL = "model guard active"
_HATCH = "////"


def _raw_aspect_ratio(power_W, speed_m_per_s, params: ModelParameters):
    """Unguarded L/W0 = 1 + (D q + E) v."""
    return 1.0 + (params.D_s_per_m_W * power_W + params.E_s_per_m) * speed_m_per_s


def operating_window_grid(params: ModelParameters, resolution: int = 161, box: InputBox | None = None):
    """Steady state on a regular grid over ``box`` (the actuator box U by default).

    Returns
    -------
    dict with arrays ``power_W`` (nx,), ``speed_m_per_s`` (ny,), and (ny, nx)
    arrays ``height_m``, ``temperature_K``, ``guard_active`` (bool).
    """
    if resolution < 2:
        raise ValueError(f"resolution = {resolution!r}: must be >= 2")
    box = box or InputBox.actuator(params)
    power = np.linspace(box.power_min_W, box.power_max_W, resolution)
    speed = np.linspace(box.speed_min_m_per_s, box.speed_max_m_per_s, resolution)
    P, V = np.meshgrid(power, speed)
    ss = coupled_steady_state(P, V, params)
    return {
        "power_W": power,
        "speed_m_per_s": speed,
        "height_m": np.asarray(ss.height_m),
        "temperature_K": np.asarray(ss.temperature_K),
        "guard_active": _raw_aspect_ratio(P, V, params) < params.min_aspect_ratio,
    }


def _draw_panel(ax, fig, grid, values, *, title, colorbar_label, cmap, fmt, params, tightened, tightening,
                extra_contour=None):
    """One contour map with V, the guard region and labelled iso-lines."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch, Rectangle
    from matplotlib.ticker import MaxNLocator

    x = grid["power_W"]
    y = grid["speed_m_per_s"] * 1e3  # mm/s
    guard = grid["guard_active"]
    # Colour levels span the trustworthy region, so that a hot spot under the
    # guard does not wash out the rest of the map; larger values share the top colour.
    trusted = values[~guard] if (~guard).any() else values.ravel()
    levels = MaxNLocator(nbins=14).tick_values(float(trusted.min()), float(trusted.max()))
    extend = "max" if values.max() > levels[-1] else "neither"
    filled = ax.contourf(x, y, values, levels=levels, cmap=cmap, extend=extend)
    lines = ax.contour(x, y, values, levels=levels[1:-1], colors="k", linewidths=0.6, alpha=0.85)
    ax.clabel(lines, inline=True, fontsize=7, fmt=fmt)
    cbar = fig.colorbar(filled, ax=ax)
    cbar.set_label(colorbar_label)

    handles: list[Any] = []  # legend entries: lines and patches
    if extra_contour is not None:
        level, label = extra_contour
        if values.min() < level < values.max():
            ax.contour(x, y, values, levels=[level], colors="tab:blue", linewidths=1.6, linestyles="--")
            handles.append(Line2D([], [], color="tab:blue", linestyle="--", linewidth=1.6, label=label))

    if guard.any():
        ax.contourf(x, y, guard.astype(float), levels=[0.5, 1.5], colors="none", hatches=[_HATCH])
        ax.contour(x, y, guard.astype(float), levels=[0.5], colors="crimson", linewidths=1.2)
        rows, cols = np.nonzero(guard)
        ax.annotate(
            _GUARD_LABEL, xy=(x[cols].mean(), y[rows].mean()), xytext=(0.80, 0.78),
            textcoords="axes fraction", ha="right", fontsize=8, color="crimson",
            bbox=dict(boxstyle="round", fc="white", ec="crimson", alpha=0.9),
            arrowprops=dict(arrowstyle="->", color="crimson"),
        )
        handles.append(Patch(facecolor="white", edgecolor="crimson", hatch=_HATCH,
                             label=f"{_GUARD_LABEL} (L/W < {params.min_aspect_ratio:g}, floored)"))

    ax.add_patch(Rectangle(
        (tightened.power_min_W, tightened.speed_min_m_per_s * 1e3),
        tightened.power_max_W - tightened.power_min_W,
        (tightened.speed_max_m_per_s - tightened.speed_min_m_per_s) * 1e3,
        fill=False, edgecolor="white", linewidth=2.2, linestyle="-", zorder=5,
    ))
    ax.add_patch(Rectangle(
        (tightened.power_min_W, tightened.speed_min_m_per_s * 1e3),
        tightened.power_max_W - tightened.power_min_W,
        (tightened.speed_max_m_per_s - tightened.speed_min_m_per_s) * 1e3,
        fill=False, edgecolor="black", linewidth=1.0, linestyle="--", zorder=6,
    ))
    handles.insert(0, Line2D([], [], color="black", linestyle="--", linewidth=1.2,
                             label=f"tightened box V (factor {tightening:g})"))
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.12), ncol=2, fontsize=8,
              frameon=False)
    ax.set_xlabel("laser power q [W]")
    ax.set_ylabel("scanning speed v [mm/s]")
    ax.set_title(title, fontsize=10)
    ax.set_xlim(x[0], x[-1])
    ax.set_ylim(y[0], y[-1])


def _box_dict(box: InputBox) -> dict:
    return {
        "power_W": [box.power_min_W, box.power_max_W],
        "speed_m_per_s": [box.speed_min_m_per_s, box.speed_max_m_per_s],
    }


def _draw_maps(out: Path, params: ModelParameters, grid: dict, actuator: InputBox, tightened: InputBox,
               tightening: float) -> list[Path]:
    """The height and temperature maps, each alone and side by side; their paths."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    height_mm = grid["height_m"] * 1e3
    temperature = grid["temperature_K"]
    panels = {
        "height": dict(
            values=height_mm, title="Steady-state layer height $H_{ss}$ [mm]",
            colorbar_label="$H_{ss}$ [mm]", cmap="YlGnBu", fmt="%.2f",
            extra_contour=None,
        ),
        "temperature": dict(
            values=temperature, title="Steady-state melt-pool temperature $T_{ss}$ [K]",
            colorbar_label="$T_{ss}$ [K]", cmap="YlOrRd", fmt="%.0f",
            extra_contour=(params.melting_temperature_K,
                           f"$T_{{ss}} = T_m$ = {params.melting_temperature_K:g} K (no deposition below)"),
        ),
    }
    common = dict(params=params, tightened=tightened, tightening=tightening)
    written: list[Path] = []
    for key, name in (("height", HEIGHT_MAP), ("temperature", TEMPERATURE_MAP)):
        fig, ax = plt.subplots(figsize=(7.5, 5.5), layout="constrained")
        _draw_panel(ax, fig, grid, **panels[key], **common)
        path = out / name
        fig.savefig(path, dpi=130)
        plt.close(fig)
        written.append(path)

    fig, axes = plt.subplots(1, 2, figsize=(14, 5.5), layout="constrained")
    for ax, key in zip(axes, ("height", "temperature")):
        _draw_panel(ax, fig, grid, **panels[key], **common)
    fig.suptitle(
        "Operating window of the coupled steady state (Eqs. 3 and 6) over the actuator box U "
        f"= [{actuator.power_min_W:g}, {actuator.power_max_W:g}] W x "
        f"[{actuator.speed_min_m_per_s * 1e3:g}, {actuator.speed_max_m_per_s * 1e3:g}] mm/s",
        fontsize=11,
    )
    path = out / COMBINED_MAP
    fig.savefig(path, dpi=130)
    plt.close(fig)
    written.append(path)
    return written


def _summary(params: ModelParameters, grid: dict, inside: dict, actuator: InputBox, tightened: InputBox,
             tightening: float, resolution: int, written: list[Path]) -> dict:
    """The content of ``operating_window.json``: the boxes and the ranges of the steady state over U and V."""
    temperature = grid["temperature_K"]
    return {
        "description": "coupled steady state H_ss, T_ss of Eqs. (3) and (6); SI units",
        "resolution": int(resolution),
        "actuator_box_U": _box_dict(actuator),
        "tightening": float(tightening),
        "tightened_box_V": _box_dict(tightened),
        "inside_V": {
            "height_m": [float(inside["height_m"].min()), float(inside["height_m"].max())],
            "temperature_K": [float(inside["temperature_K"].min()), float(inside["temperature_K"].max())],
            "guard_active_fraction": float(inside["guard_active"].mean()),
        },
        "over_U": {
            "height_m": [float(grid["height_m"].min()), float(grid["height_m"].max())],
            "temperature_K": [float(temperature.min()), float(temperature.max())],
            "guard_active_fraction": float(grid["guard_active"].mean()),
        },
        "min_aspect_ratio": float(params.min_aspect_ratio),
        "maps": [p.name for p in written],
    }


def write_operating_window_maps(params: ModelParameters, out_dir, tightening: float = 0.9,
                                resolution: int = 161) -> list[Path]:
    """Write the operating-window maps and their JSON summary.

    Parameters
    ----------
    params : ModelParameters
        The model parameters (the actuator box U is taken from them).
    out_dir : path-like
        Folder to write to; created if missing.
    tightening : float
        Factor of the tightened box V = ``InputBox.actuator(params).tightened(tightening)``.
    resolution : int
        Grid points per axis.

    Returns
    -------
    list of Path
        ``operating_window_height.png``, ``operating_window_temperature.png``,
        ``operating_window.png`` (both side by side) and ``operating_window.json``,
        in that order.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    actuator = InputBox.actuator(params)
    tightened = actuator.tightened(tightening)
    grid = operating_window_grid(params, resolution, actuator)
    inside = operating_window_grid(params, resolution, tightened)
    written = _draw_maps(out, params, grid, actuator, tightened, tightening)
    summary = _summary(params, grid, inside, actuator, tightened, tightening, resolution, written)
    path = out / SUMMARY_JSON
    path.write_text(json.dumps(summary, indent=2) + "\n")
    written.append(path)
    return written
