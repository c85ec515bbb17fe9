"""PNG figures of the three-controller comparison, laid out like the paper's Figs. 3-8."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display on a controller or in CI
import matplotlib.pyplot as plt

from ehs_rt.record import RunRecord

STYLE = {
    "pid": {"color": "tab:blue", "label": "C1: PID"},
    "pid_prop": {"color": "tab:orange", "label": "C2: PID + proportional u_F"},
    "pid_rise": {"color": "tab:green", "label": "proposed: PID + RISE u_F"},
}
ZOOM_S = (45.0, 50.0)
# C2's line wide and pale, drawn under the others: where it coincides with the proposed
# controller's, both still show.
LINE = {"pid_prop": {"lw": 3.0, "alpha": 0.5}}


def save_figure(fig: plt.Figure, out_dir: Path, name: str, names: list[str]) -> None:
    """Write ``fig`` as out_dir/name (laid out tight, closed after) and add name to names."""
    fig.tight_layout()
    fig.savefig(out_dir / name, dpi=110)
    plt.close(fig)
    names.append(name)


def _error_plot(ax: plt.Axes, runs: dict[str, RunRecord], which: str,
                window: tuple[float, float] | None) -> None:
    for controller, result in runs.items():
        t = result.column("time_s")
        y1 = result.column("position1_m")
        y2 = result.column("position2_m")
        r = result.column("reference_m")
        mask = slice(None) if window is None else (t >= window[0]) & (t <= window[1])
        line = {"lw": 1.0, **LINE.get(controller, {})}
        if which == "sync":
            ax.plot(t[mask], (y1 - y2)[mask] * 1e3, **line, **STYLE[controller])
        else:
            ax.plot(t[mask], (r - y1)[mask] * 1e3, **line, **STYLE[controller])
            ax.plot(t[mask], (r - y2)[mask] * 1e3, ls="--", **line,
                    color=STYLE[controller]["color"])
    ax.set_xlabel("time / s")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)


def _tracking_figure(case: str, runs: dict[str, RunRecord], out_dir: Path,
                     names: list[str], file_format: str) -> None:
    """The tracking errors, and below them each controller's mean tracking error minus C1's:
    the three curves above coincide to a fraction of a millimetre, so the lower panel is
    where the difference shows (C1 is its zero line)."""
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True,
                                      gridspec_kw={"height_ratios": [3, 2]})
    _error_plot(top, runs, "tracking", None)
    top.set_xlabel("")
    top.set_ylabel("r - y / mm\n(solid: cyl. 1, dashed: cyl. 2)")
    top.set_title(f"{case}: tracking errors")

    def mean_error(result: RunRecord):
        return result.column("reference_m") - 0.5 * (result.column("position1_m")
                                                     + result.column("position2_m"))

    base = mean_error(runs["pid"]) if "pid" in runs else None
    for controller, result in runs.items():
        if base is not None:
            bottom.plot(result.column("time_s"), (mean_error(result) - base) * 1e3,
                        **{"lw": 1.0, **LINE.get(controller, {})}, **STYLE[controller])
    bottom.set_xlabel("time / s")
    bottom.set_ylabel("mean r - y minus C1's / mm")
    bottom.grid(True, alpha=0.3)
    bottom.legend(loc="upper right", fontsize=8)
    save_figure(fig, out_dir, f"{case}_tracking_errors.{file_format}", names)


def comparison_figures(runs: dict[str, dict[str, RunRecord]], out_dir: Path,
                       file_format: str = "png") -> list[str]:
    """Write per case: the command (Figs. 3/6), tracking errors, synchronization errors
    (Figs. 4/7) and the 45-50 s zoom (Figs. 5/8), as ``file_format`` (png, svg, pdf).
    Returns the file names written."""
    names: list[str] = []
    for case, by_controller in runs.items():
        first = next(iter(by_controller.values()))
        fig, ax = plt.subplots(figsize=(7, 3))
        ax.plot(first.column("time_s"), first.column("reference_m"), color="k", lw=1.0)
        ax.set_xlabel("time / s")
        ax.set_ylabel("desired position / m")
        ax.set_title(f"{case}: position command")
        ax.grid(True, alpha=0.3)
        save_figure(fig, out_dir, f"{case}_command.{file_format}", names)

        _tracking_figure(case, by_controller, out_dir, names, file_format)
        for which, zoom, ylabel, title, name in (
                ("sync", None, "y1 - y2 / mm", "synchronization errors", "sync_errors"),
                ("sync", ZOOM_S, "y1 - y2 / mm",
                 f"synchronization errors, {ZOOM_S[0]:g}-{ZOOM_S[1]:g} s", "sync_errors_zoom")):
            fig, ax = plt.subplots(figsize=(7, 3.5))
            _error_plot(ax, by_controller, which, zoom)
            ax.set_ylabel(ylabel)
            ax.set_title(f"{case}: {title}")
            save_figure(fig, out_dir, f"{case}_{name}.{file_format}", names)
    return names
