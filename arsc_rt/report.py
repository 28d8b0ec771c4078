"""Figures from a run directory, like the seeds' Fig. 8–12.

``write_figures(run_dir)`` reads ``steps.csv`` and writes PNGs: the regulated output against
its reference (Fig. 8, the cutting force), the feed (Fig. 9), the drive input (Fig. 10), the
adaptive gains (Fig. 11), the model estimates (Fig. 12) and the depth of cut, plus one
overview with all panels. Every figure is titled with the job, the law and the pole case
(from ``summary.json``, else ``config.yaml``, next to ``steps.csv``); every axis has its unit;
the gains and estimates carry the seeds' names (``k``, ``γ01``; ``−a1[force,feed]`` for the
entry of −A1 relating the force to the past feed, ``b0[force,u]`` for B0), in a legend beside
the plot so that it covers no data.

matplotlib is the ``plot`` extra: without it :class:`FiguresUnavailable` names what to install.
"""

from __future__ import annotations

import json
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from arsc_rt.errors import ArscError
from arsc_rt.service.record import read_steps

LAW_LABELS = {
    "arsc": "ARSC",
    "fixed_servo": "robust servo, fixed gains",
    "pi": "fixed-gain PI",
    "constant_feed": "constant feed",
    "oracle": "frozen-time oracle",
}
#: Unit suffixes of channel names (``force_n``, ``angle_rad``) and how an axis shows them.
_UNITS = {"n": "N", "rad": "rad", "deg": "°", "mm": "mm", "v": "V", "mm_min": "mm/min"}
_OUTPUT_NAMES = {"force_peak": "force", "feed": "feed"}


class FiguresUnavailable(ArscError):
    """The figures cannot be drawn here (matplotlib, the ``plot`` extra, is not installed)."""


@dataclass(frozen=True)
class RunInfo:
    """What a figure says about its run: the title and the names of the outputs."""

    title: str
    output_label: str
    output_names: tuple[str, ...]


@dataclass(frozen=True)
class Panel:
    name: str
    ylabel: str
    series: list[tuple[str, str]]
    #: A legend for each series (the gains and estimates), placed beside the axes.
    legend_outside: bool = False


def pyplot() -> Any:
    """matplotlib's pyplot on the Agg backend, or :class:`FiguresUnavailable`."""
    try:
        import matplotlib
    except ImportError:
        raise FiguresUnavailable(
            "matplotlib is not installed; install the plot extra: pip install 'arsc-rt[plot]'"
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _columns(rows: list[dict[str, float | str]], key: str) -> np.ndarray:
    return np.array([float(r[key]) if isinstance(r.get(key), float) else np.nan for r in rows])


def _read_json(path: Path) -> dict[str, Any]:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _read_config(path: Path) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except (OSError, yaml.YAMLError):  # no or a damaged config.yaml: the figures come with a plainer title
        return {}
    return data if isinstance(data, dict) else {}


def _unit_label(what: str, channel: str) -> str:
    """``cutting force [N]`` from a channel name with a unit suffix (``force_n``)."""
    for suffix in sorted(_UNITS, key=len, reverse=True):
        if channel.endswith("_" + suffix):
            return f"{what} [{_UNITS[suffix]}]"
    return what


def run_info(run: Path, header: list[str]) -> RunInfo:
    """The title and output names of the run in ``run`` (summary.json, config.yaml, steps.csv)."""
    summary = _read_json(run / "summary.json")
    cfg = _read_config(run / "config.yaml")
    job = summary.get("job") or (cfg.get("job") or {}).get("name") or run.name
    law = summary.get("law")
    case = summary.get("pole_case", (cfg.get("control") or {}).get("pole_case"))
    parts = [str(job)]
    if law:
        parts.append(LAW_LABELS.get(str(law), str(law)))
    parts.append(f"pole case {case}" if case is not None else "custom poles")
    outputs = [h for h in header if re.fullmatch(r"y\d+_\w+", h)]
    channels = [str(o.get("channel", "")) for o in ((cfg.get("measurement") or {}).get("outputs") or [])]
    names = []
    for i, col in enumerate(outputs):
        kind = col.split("_", 1)[1]
        channel = channels[i] if i < len(channels) else ""
        names.append(_OUTPUT_NAMES.get(kind) or (re.sub(r"_[a-z]+$", "", channel) if channel else f"y{i}"))
    first_kind = outputs[0].split("_", 1)[1] if outputs else ""
    first_channel = channels[0] if channels else ""
    if first_kind == "force_peak":
        label = _unit_label("peak cutting force", first_channel or "force_n")
    else:
        label = _unit_label(names[0] if names else "regulated output", first_channel)
    return RunInfo(f"{parts[0]}: {', '.join(parts[1:])}", label, tuple(names))


def gain_label(name: str) -> str:
    """``g01`` → γ01, ``k11`` → k11 (mathtext subscripts), as the seeds name the gains."""
    m = re.fullmatch(r"(g|k)(\d*)", name)
    if not m:
        return name
    symbol = r"\gamma" if m.group(1) == "g" else "k"
    return f"${symbol}_{{{m.group(2)}}}$" if m.group(2) else f"${symbol}$"


def estimate_label(column: str, outputs: tuple[str, ...]) -> str:
    """``theta0_mA1_0_1`` → ``−a1[force,feed]``; ``theta0_B0_0_0`` → ``b0[force,u]``.

    The entry of row ``i`` of Θ: the model of output ``i`` (the first name); its column is a
    past output (−A_k) or an input (B_k), the second name.
    """
    m = re.fullmatch(r"theta(\d+)_(m?)([AB])(\d+)_(\d+)_(\d+)", column)
    if not m:
        return column
    _, minus, mat, lag, i, j = m.groups()
    row = outputs[int(i)] if int(i) < len(outputs) else f"y{i}"
    if mat == "A":
        col = outputs[int(j)] if int(j) < len(outputs) else f"y{j}"
    else:
        col = "u" if int(j) == 0 else f"u{j}"
    return f"{'−' if minus else ''}{mat.lower()}{lag}[{row},{col}]"


def panels_for(header: list[str], info: RunInfo) -> list[Panel]:
    return [
        Panel("output", info.output_label, [("output", "measured"), ("reference", "reference")]),
        Panel("feed", "feed [mm/min]", [("feed_mm_min", "feed")]),
        Panel("input", "drive input [V]", [("u", "u")]),
        Panel(
            "gains",
            "ARSC gains",
            [(h, gain_label(h.removeprefix("gain_"))) for h in header if h.startswith("gain_")],
            legend_outside=True,
        ),
        Panel(
            "estimates",
            "model estimates θ",
            [(h, estimate_label(h, info.output_names)) for h in header if h.startswith("theta")],
            legend_outside=True,
        ),
        Panel("depth", "depth of cut [mm]", [("depth_mm", "depth")]),
    ]


def _plot(ax: Any, t: np.ndarray, rows: list[dict[str, float | str]], panel: Panel, lw: float) -> None:
    for key, label in panel.series:
        ax.plot(t, _columns(rows, key), "--" if key == "reference" else "-", lw=lw, label=label)
    ax.set_ylabel(panel.ylabel)
    ax.grid(True, alpha=0.3)
    if panel.legend_outside:
        ncol = 1 if len(panel.series) <= 8 else 2
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, ncol=ncol, borderaxespad=0.0)
    elif len(panel.series) > 1:
        ax.legend(loc="best", fontsize=8)


def panel_figure(plt: Any, panel: Panel, t: np.ndarray, rows: list[dict[str, float | str]], info: RunInfo) -> Any:
    """One panel as its own titled figure (``fig_<name>.png``)."""
    fig, ax = plt.subplots(figsize=(9 if panel.legend_outside else 8, 3.4), layout="constrained")
    _plot(ax, t, rows, panel, lw=1.2)
    ax.set_xlabel("time [s]")
    ax.set_title(info.title, fontsize=10)
    return fig


def overview_figure(
    plt: Any, panels: list[Panel], t: np.ndarray, rows: list[dict[str, float | str]], info: RunInfo
) -> Any:
    """Every panel, one above the other, under one title (``fig_overview.png``)."""
    fig, axes = plt.subplots(len(panels), 1, figsize=(10, 2.3 * len(panels)), sharex=True, layout="constrained")
    for ax, panel in zip(np.atleast_1d(axes), panels):
        _plot(ax, t, rows, panel, lw=1.0)
        ax.yaxis.label.set_fontsize(8)
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    fig.suptitle(info.title, fontsize=11)
    return fig


def load_run(run_dir: str | Path) -> tuple[RunInfo, np.ndarray, list[dict[str, float | str]], list[Panel]]:
    """The run's title, time axis, rows and the panels it has data for."""
    run = Path(run_dir)
    header, rows = read_steps(run / "steps.csv")
    info = run_info(run, header)
    t = _columns(rows, "t_s")
    panels = [p for p in panels_for(header, info) if p.series and not all(np.isnan(_columns(rows, p.series[0][0])))]
    return info, t, rows, panels


def _save(fig: Any, path: Path, dpi: int) -> None:
    """Write one PNG whole or not at all (a full disk leaves no torn figure)."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        fig.savefig(tmp, dpi=dpi, format="png")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_figures(run_dir: str | Path) -> list[Path]:
    """Write the figures of ``run_dir`` and return their paths (none for an empty record).

    Raises
    ------
    FiguresUnavailable
        matplotlib is not installed.
    FileNotFoundError
        ``run_dir`` holds no ``steps.csv``.
    OSError
        A figure could not be written (it is then not there at all).
    """
    plt = pyplot()
    run = Path(run_dir)
    info, t, rows, panels = load_run(run)
    if not rows:
        return []
    written: list[Path] = []
    for panel in panels:
        fig = panel_figure(plt, panel, t, rows, info)
        path = run / f"fig_{panel.name}.png"
        try:
            _save(fig, path, dpi=110)
        finally:
            plt.close(fig)
        written.append(path)
    fig = overview_figure(plt, panels, t, rows, info)
    path = run / "fig_overview.png"
    try:
        _save(fig, path, dpi=100)
    finally:
        plt.close(fig)
    written.append(path)
    return written
