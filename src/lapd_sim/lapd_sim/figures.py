"""PNG figures of closed-loop runs in the layout of the paper's Figs. 7-13.

* :func:`write_figures` (one run): Fig. 7 outputs with desired profile and
  dashed tube bounds, Fig. 8 laser power (applied vs nominal, and the
  ancillary part applied - nominal), Fig. 9 the same for the scanning speed.
* :func:`write_comparison_figures` (several runs, e.g. tube vs non-tube MPC
  for Figs. 10-11, or ancillary 1 vs 2 for Figs. 12-13): outputs of each run
  against the desired profile, and their tracking errors.

Axes in human units: s in mm, H in mm, T in K, power in W, speed in mm/s.
Uses the non-interactive Agg backend, so no display is needed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from lapd_sim.metrics import Trace

_DPI = 130
_SIZE_TWO = (8.0, 6.0)


def _finite(column: np.ndarray) -> bool:
    return bool(np.isfinite(column).any())


def _save(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=_DPI)
    plt.close(fig)
    return path


def _tube(ax, s, low, high) -> None:
    """Draw the tube of Eq. (30) as a band.

    The reachable set restarts from {0} at every re-plan (the nominal state is
    reset to the measurement, Table 2), so the band is a saw tooth; its
    dashed outline is the widest set of each plan, an envelope that holds for
    the whole reference segment.
    """
    if not (_finite(low) and _finite(high)):
        return
    ax.fill_between(s, low, high, color="r", alpha=0.12, linewidth=0.0, label="tube (reachable sets)")
    width = high - low
    # A plan starts where the width falls back (to zero without noise).
    starts = np.flatnonzero(np.r_[True, np.diff(width) < -1e-12 * np.nanmax(np.abs(width))])
    envelope_low, envelope_high = np.empty_like(low), np.empty_like(high)
    for begin, end in zip(starts, np.r_[starts[1:], len(s)]):
        half = np.nanmax(width[begin:end]) / 2.0
        centre = (low[begin:end] + high[begin:end]) / 2.0
        envelope_low[begin:end], envelope_high[begin:end] = centre - half, centre + half
    ax.plot(s, envelope_low, "r--", linewidth=0.8, label="tube boundary (per plan)")
    ax.plot(s, envelope_high, "r--", linewidth=0.8)


def _outputs_figure(trace: Trace, title: str, path: Path) -> Path:
    s = trace.s_m * 1e3
    fig, (ax_h, ax_t) = plt.subplots(2, 1, figsize=_SIZE_TWO, sharex=True)
    ax_h.plot(s, trace.height_m * 1e3, color="C0", label="actual")
    ax_h.plot(s, trace.height_ref_m * 1e3, color="k", linewidth=1.0, label="desired")
    _tube(ax_h, s, trace.tube_height_low_m * 1e3, trace.tube_height_high_m * 1e3)
    ax_h.set_ylabel("layer height H [mm]")
    ax_h.legend(loc="best", fontsize=8)
    ax_h.grid(alpha=0.3)
    ax_t.plot(s, trace.temperature_K, color="C1", label="actual")
    ax_t.plot(s, trace.temperature_ref_K, color="k", linewidth=1.0, label="desired")
    _tube(ax_t, s, trace.tube_temperature_low_K, trace.tube_temperature_high_K)
    ax_t.set_ylabel("melt-pool temperature T [K]")
    ax_t.set_xlabel("track position s [mm]")
    ax_t.legend(loc="best", fontsize=8)
    ax_t.grid(alpha=0.3)
    fig.suptitle(f"{title}: layer height and pool temperature".strip(": "))
    return _save(fig, path)


def _input_figure(trace: Trace, title: str, path: Path, kind: str) -> Path:
    s = trace.s_m * 1e3
    if kind == "power":
        applied, nominal, scale = trace.applied_power_W, trace.nominal_power_W, 1.0
        label, name, anc = "laser power q [W]", "Laser power", "ancillary power [W]"
    else:
        applied, nominal, scale = trace.applied_speed_m_per_s, trace.nominal_speed_m_per_s, 1e3
        label, name, anc = "scanning speed v [mm/s]", "Scanning speed", "ancillary speed [mm/s]"
    fig, (ax_u, ax_a) = plt.subplots(2, 1, figsize=_SIZE_TWO, sharex=True)
    ax_u.step(s, applied * scale, where="post", color="C0", label="applied")
    if _finite(nominal):
        ax_u.step(s, nominal * scale, where="post", color="k", linestyle="--", linewidth=1.0,
                  label="nominal (NMPC)")
    ax_u.set_ylabel(label)
    ax_u.legend(loc="best", fontsize=8)
    ax_u.grid(alpha=0.3)
    ancillary = (applied - nominal) * scale
    ax_a.step(s, ancillary, where="post", color="C2", label="ancillary = applied - nominal")
    ax_a.axhline(0.0, color="k", linewidth=0.6)
    ax_a.set_ylabel(anc)
    ax_a.set_xlabel("track position s [mm]")
    ax_a.legend(loc="best", fontsize=8)
    ax_a.grid(alpha=0.3)
    fig.suptitle(f"{title}: {name.lower()}".strip(": "))
    return _save(fig, path)


def write_figures(trace: Trace, out_dir: str | Path, title: str = "") -> list[Path]:
    """Figs. 7-9 of one run as PNGs in ``out_dir``.

    Returns
    -------
    [fig7_outputs.png, fig8_power.png, fig9_speed.png]
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return [
        _outputs_figure(trace, title, out / "fig7_outputs.png"),
        _input_figure(trace, title, out / "fig8_power.png", "power"),
        _input_figure(trace, title, out / "fig9_speed.png", "speed"),
    ]


def write_comparison_figures(
    traces: Mapping[str, Trace],
    out_dir: str | Path,
    names: Sequence[str] = ("fig10_outputs_comparison", "fig11_errors_comparison"),
    title: str = "",
) -> list[Path]:
    """Outputs and tracking errors of several runs (Figs. 10-11, or 12-13 with other ``names``).

    Parameters
    ----------
    traces : mapping label -> Trace
        The runs, e.g. ``{"tube MPC": a, "non-tube MPC": b}``; the desired
        profile is taken from the first.
    names : two file stems
        Of the outputs figure and the errors figure (``.png`` appended).

    Returns
    -------
    [outputs PNG, errors PNG]
    """
    if not traces:
        raise ValueError("no traces to compare")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    first = next(iter(traces.values()))
    prefix = f"{title}: " if title else ""

    fig, (ax_h, ax_t) = plt.subplots(2, 1, figsize=_SIZE_TWO, sharex=True)
    ax_h.plot(first.s_m * 1e3, first.height_ref_m * 1e3, color="k", linewidth=1.0, label="desired")
    ax_t.plot(first.s_m * 1e3, first.temperature_ref_K, color="k", linewidth=1.0, label="desired")
    for i, (label, trace) in enumerate(traces.items()):
        style = "-" if i == 0 else "--"
        ax_h.plot(trace.s_m * 1e3, trace.height_m * 1e3, style, color=f"C{i}", label=label)
        ax_t.plot(trace.s_m * 1e3, trace.temperature_K, style, color=f"C{i}", label=label)
    ax_h.set_ylabel("layer height H [mm]")
    ax_t.set_ylabel("melt-pool temperature T [K]")
    ax_t.set_xlabel("track position s [mm]")
    for ax in (ax_h, ax_t):
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{prefix}layer height and pool temperature")
    outputs = _save(fig, out / f"{names[0]}.png")

    fig, (ax_h, ax_t) = plt.subplots(2, 1, figsize=_SIZE_TWO, sharex=True)
    for i, (label, trace) in enumerate(traces.items()):
        style = "-" if i == 0 else "--"
        ax_h.plot(trace.s_m * 1e3, (trace.height_m - trace.height_ref_m) * 1e3, style, color=f"C{i}", label=label)
        ax_t.plot(trace.s_m * 1e3, trace.temperature_K - trace.temperature_ref_K, style, color=f"C{i}", label=label)
    ax_h.set_ylabel("height error H - H_d [mm]")
    ax_t.set_ylabel("temperature error T - T_d [K]")
    ax_t.set_xlabel("track position s [mm]")
    for ax in (ax_h, ax_t):
        ax.axhline(0.0, color="k", linewidth=0.6)
        ax.legend(loc="best", fontsize=8)
        ax.grid(alpha=0.3)
    fig.suptitle(f"{prefix}tracking errors")
    errors = _save(fig, out / f"{names[1]}.png")
    return [outputs, errors]


def write_wall_figure(layers: Sequence, layer_metrics: Sequence[Mapping], track_length_m: float,
                      path: str | Path, title: str = "") -> Path:
    """The wall of a multi-layer build: errors as maps over layer and part position, and per layer.

    Parameters
    ----------
    layers : sequence of lapd_sim.build_run.LayerRun
        The deposited layers, in order (their traces in the track coordinate s).
    layer_metrics : sequence of mapping
        The build's ``metrics["layers"]`` (the bars: after each layer's start transient).
    track_length_m : float
        Length of the layers [m]; a layer that ran back is drawn at x = L - s.
    path : path-like
        The PNG to write.

    The top row maps |H - H_d| [mm] and |T - T_d| [K] over the part position x
    (mm, the wall's own coordinate) and the layer index (colours up to the 99th
    percentile, brighter above); the bottom row has
    each layer's maximum height error and mean temperature error.
    """
    x_mm = np.linspace(0.0, track_length_m, 401) * 1e3
    height_map = np.full((len(layers), x_mm.size), np.nan)
    temperature_map = np.full_like(height_map, np.nan)
    for row, layer in enumerate(layers):
        x = layer.part_position_m(track_length_m) * 1e3
        order = np.argsort(x)
        if x.size < 2:
            continue
        inside = (x_mm >= x[order][0]) & (x_mm <= x[order][-1])
        height_error = np.abs(layer.trace.height_m - layer.trace.height_ref_m)[order] * 1e3
        temperature_error = np.abs(layer.trace.temperature_K - layer.trace.temperature_ref_K)[order]
        height_map[row, inside] = np.interp(x_mm[inside], x[order], height_error)
        temperature_map[row, inside] = np.interp(x_mm[inside], x[order], temperature_error)
    index = np.array([layer.index for layer in layers])
    fig, axes = plt.subplots(2, 2, figsize=(11.0, 7.0))
    edges_x = np.r_[x_mm[0], 0.5 * (x_mm[1:] + x_mm[:-1]), x_mm[-1]]
    edges_layer = np.arange(len(layers) + 1) - 0.5
    for ax, data, label in ((axes[0, 0], height_map, "|H - H_d| [mm]"),
                            (axes[0, 1], temperature_map, "|T - T_d| [K]")):
        # the colour scale is the 99th percentile: each layer's start transient (a sliver at x = 0 or
        # x = L, outside the metrics) would otherwise flatten the rest of the wall into one colour
        top = float(np.nanpercentile(data, 99)) if np.isfinite(data).any() else 1.0
        mesh = ax.pcolormesh(edges_x, edges_layer, data, shading="flat", cmap="viridis", vmin=0.0, vmax=top)
        fig.colorbar(mesh, ax=ax, label=label)
        ax.set_xlabel("part position x [mm]")
        ax.set_ylabel("layer")
        ax.set_yticks(np.arange(len(layers)), [str(i) for i in index])
    for ax, key, label in ((axes[1, 0], "max_abs_height_error_mm", "max |H - H_d| [mm]"),
                           (axes[1, 1], "mean_abs_temperature_error_K", "mean |T - T_d| [K]")):
        values = [np.nan if entry[key] is None else entry[key] for entry in layer_metrics]
        ax.bar([entry["layer"] for entry in layer_metrics], values, color="C0")
        ax.set_xlabel("layer")
        ax.set_ylabel(label)
        ax.set_xticks(index)
    if title:
        fig.suptitle(title)
    return _save(fig, Path(path))
