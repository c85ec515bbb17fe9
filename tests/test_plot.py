"""`ehs-rt plot`: the figures of a lockstep run with a fault, checked on the matplotlib
Figures before they are saved; a cut file, an .npz, and inputs that cannot be plotted."""

from __future__ import annotations

import argparse

import matplotlib
import numpy as np
import pytest

from ehs_rt import runtime
from ehs_rt.apps import cli, plot
from ehs_rt.metrics import sync_and_tracking
from ehs_rt.record import TEL_COLUMNS
from ehs_rt.telemetry import (
    CHUNK_HEADER_BYTES,
    TelemetryRing,
    TelemetryWriter,
    read_telemetry,
)

matplotlib.use("Agg")
import matplotlib.pyplot as plt

TIME_FIGURES = ("positions", "tracking", "sync", "force", "commands", "pressures")


@pytest.fixture(scope="module")
def faulted(config, tmp_path_factory):
    """2 s lockstep, position 1 frames stop at 1 s: sensor_missing after 4 cycles."""
    run_dir = tmp_path_factory.mktemp("plot") / "run"
    opts = runtime.RunOptions(case="sine", controller="pid_rise", backend="virtual",
                              channel="plot-faulted", lockstep=True, duration_s=2.0,
                              progress=False, announce=False, run_dir=str(run_dir),
                              inject=("drop:position1@1.0",))
    outcome = runtime.run(config, opts)
    return outcome, run_dir


@pytest.fixture(scope="module")
def figures(config, faulted):
    _outcome, run_dir = faulted
    run = plot.load_run(run_dir)
    figs = plot.build_figures(run, config.runtime.windows_s)
    yield run, figs
    for fig in figs.values():
        plt.close(fig)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ehs-rt")
    plot.register(parser.add_subparsers(dest="command", required=True))
    return parser


def _plot(*argv: str) -> int:
    args = _parser().parse_args(["plot", *argv])
    return args.func(args)


def _labels(ax) -> list[str]:
    return [line.get_label() for line in ax.lines]


def _fault_lines(ax):
    return [line for line in ax.lines if line.get_label().startswith("fault at")]


def test_the_command_writes_every_png_and_prints_the_paths(faulted, tmp_path, capsys):
    _outcome, run_dir = faulted
    assert cli.main(["plot", str(run_dir), "--out", str(tmp_path)]) == 0
    printed = capsys.readouterr().out.split()
    expected = [str(tmp_path / f"run-{name}.png") for name in plot.FIGURES]
    assert printed == expected
    for path in expected:
        with open(path, "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"


def test_time_plots_have_their_series_states_and_the_fault(faulted, figures):
    outcome, _run_dir = faulted
    _run, figs = figures
    (fault,) = outcome.faults
    assert fault["cause"] == "sensor_missing"
    t = outcome.result.column("time_s")
    for name in TIME_FIGURES:
        (ax,) = figs[name].axes
        assert ax.get_xlabel() == "time / s", name
        (line,) = _fault_lines(ax)
        assert list(line.get_xdata()) == pytest.approx([fault["time_s"]] * 2), name
        assert "sensor_missing" in line.get_label()
        assert any(text.get_text().strip() == "sensor_missing" for text in ax.texts)
        shaded = {p.get_label() for p in ax.patches}
        assert {"state: active", "state: fault"} <= shaded, name
        for line in ax.lines:
            if not line.get_label().startswith("fault"):
                np.testing.assert_array_equal(line.get_xdata(), t)
    ax = figs["positions"].axes[0]
    assert _labels(ax)[:3] == ["reference r", "y1", "y2"]
    assert ax.get_ylabel() == "position / m"
    np.testing.assert_array_equal(ax.lines[1].get_ydata(), outcome.result.column("position1_m"))
    ax = figs["tracking"].axes[0]
    assert _labels(ax)[:2] == ["r - y1", "r - y2"]
    r = outcome.result.column("reference_m")
    np.testing.assert_allclose(ax.lines[1].get_ydata(),
                               (r - outcome.result.column("position2_m")) * 1e3)
    ax = figs["sync"].axes[0]
    assert ax.get_ylabel() == "y1 - y2 / mm"
    y1, y2 = outcome.result.column("position1_m"), outcome.result.column("position2_m")
    np.testing.assert_allclose(ax.lines[0].get_ydata(), (y1 - y2) * 1e3)
    assert figs["force"].axes[0].get_ylabel() == "internal force / N"
    assert _labels(figs["commands"].axes[0])[:2] == ["u1 (valve 1)", "u2 (valve 2)"]
    ax = figs["pressures"].axes[0]
    assert ax.get_ylabel() == "chamber pressure / MPa"
    assert len([lab for lab in _labels(ax) if lab.startswith("cyl.")]) == 4
    # After the fault position 1 stays missing (dropped) while position 2 is still measured.
    assert np.isnan(y1[t > fault["time_s"]]).all()
    assert np.isfinite(y2[t > fault["time_s"]]).all()


def test_timing_histograms_on_log_counts(figures):
    run, figs = figures
    latency, work = figs["timing"].axes
    assert work.get_yscale() == "log" and work.get_xscale() == "log"
    assert work.get_xlabel() == "time / µs"
    counts = sum(p.get_height() for p in work.patches)
    assert counts == len(run)  # every cycle's work in the histogram
    assert "overruns: 0" in work.get_title()  # lockstep: no deadlines
    assert any(line.get_label() == "period T = 5 ms" for line in work.lines)
    # Lockstep has no wake-up latency: said, not drawn.
    assert not latency.patches
    assert any("no wake-up latency" in t.get_text() for t in latency.texts)


def test_the_summary_page(config, faulted, figures):
    outcome, _run_dir = faulted
    run, figs = figures
    fig = figs["summary"]
    (text,) = [t for ax in fig.axes for t in ax.texts if t.get_gid() == "summary-text"]
    body = text.get_text()
    assert "case sine, controller pid_rise, gains default (lockstep)" in body
    assert f"{outcome.cycles} cycles" in body
    metrics = sync_and_tracking(run.time_s, run["reference_m"], run["position1_m"],
                                run["position2_m"], config.runtime.windows_s)
    ((window, value),) = metrics["sync_error_max_m"].items()  # a 2 s run: the 0-10 window
    # In mm, as the panels beside it (the metres of the run's summary were hard to compare).
    assert window == "0-10" and f"{value * 1e3:.4f}" in body and "max |y1-y2| / mm" in body
    # The run ended inside that window: labelled with what it holds, not as the full 0-10 s.
    assert f"0-{run.time_s[-1] + run.period_s:.3g} s (of 0-10)" in body
    assert "  0-10 s  " not in body
    assert "FAULT at t = 1.015 s: sensor_missing (code 1)" in body
    assert "work" in body and "p99" in body
    titles = {ax.get_title() for ax in fig.axes}
    assert {"reference and positions", "synchronization error", "chamber pressures"} <= titles
    assert sum(len(_fault_lines(ax)) for ax in fig.axes) == 6


def _cut_inside_the_last_chunk(src, dst, rows_per_chunk: int = 64) -> int:
    """The run's rows written again by the product's writer in chunks of rows_per_chunk (a
    lockstep run is over before the writer's first pass: one chunk), cut in the middle of
    the last chunk's payload; the rows in that chunk."""
    data = read_telemetry(src)
    ring = TelemetryRing(data.columns)
    writer = TelemetryWriter(ring, dst, meta=data.meta, start=False)
    for k, row in enumerate(data.rows, start=1):
        ring.push(row)
        if k % rows_per_chunk == 0:
            writer.write_pending()
    writer.close()
    raw = dst.read_bytes()
    n = len(data) % rows_per_chunk or rows_per_chunk
    start = len(raw) - CHUNK_HEADER_BYTES - n * len(data.columns) * 8
    assert raw[start:start + 4] == b"TCHK"
    dst.write_bytes(raw[: start + CHUNK_HEADER_BYTES + n * len(data.columns) * 4])
    return n


def test_a_cut_file_plots_what_it_has_and_says_what_was_lost(faulted, tmp_path, capsys):
    outcome, run_dir = faulted
    cut = tmp_path / "cut" / runtime.TELEMETRY_FILE
    cut.parent.mkdir()
    lost = _cut_inside_the_last_chunk(run_dir / runtime.TELEMETRY_FILE, cut)
    run = plot.load_run(cut.parent)
    assert run.truncated and run.lost_rows == lost
    assert len(run) + lost == outcome.cycles
    assert _plot(str(cut.parent)) == 0
    captured = capsys.readouterr()
    assert f"truncated file: {len(run)} rows read; lost: the {lost} row(s) of the cut" \
        in captured.err
    assert len(captured.out.split()) == len(plot.FIGURES)
    assert (cut.parent / "run-summary.png").exists()


def test_an_npz_has_no_states_faults_or_timing(config, faulted, tmp_path, capsys):
    outcome, _run_dir = faulted
    npz = tmp_path / "run.npz"
    outcome.result.save_npz(npz)  # what ehs-rt run --out writes
    run = plot.load_run(npz)
    assert run.kind == "npz" and set(run.columns) == set(TEL_COLUMNS)
    figs = plot.build_figures(run, config.runtime.windows_s)
    try:
        assert "timing" not in figs
        assert not _fault_lines(figs["positions"].axes[0])
        assert not figs["positions"].axes[0].patches
        (text,) = [t for ax in figs["summary"].axes for t in ax.texts
                   if t.get_gid() == "summary-text"]
        assert ".npz: the TEL columns only" in text.get_text()
        assert "case sine, controller pid_rise" in text.get_text()
    finally:
        for fig in figs.values():
            plt.close(fig)
    assert _plot(str(npz), "--out", str(tmp_path / "figs")) == 0
    out = capsys.readouterr().out.split()
    assert len(out) == len(plot.FIGURES) - 1 and not any("timing" in p for p in out)


def test_inputs_that_cannot_be_plotted(faulted, tmp_path, capsys):
    _outcome, run_dir = faulted
    header_only = tmp_path / "header.ehst"
    data = (run_dir / runtime.TELEMETRY_FILE).read_bytes()
    header_only.write_bytes(data[: data.find(b"TCHK")])
    (tmp_path / "empty.ehst").write_bytes(b"")
    (tmp_path / "junk.ehst").write_bytes(b"not telemetry at all")
    (tmp_path / "junk.npz").write_bytes(b"PK not a zip")
    (tmp_path / "rundir").mkdir()
    cases = {
        str(tmp_path / "nope"): "no such file or directory",
        str(tmp_path / "rundir"): "no telemetry.ehst in this directory",
        str(tmp_path / "empty.ehst"): "empty file (0 bytes)",
        str(tmp_path / "junk.ehst"): "not an ehs-rt telemetry file",
        str(header_only): "no rows: the run wrote its header but no complete chunk",
        str(tmp_path / "junk.npz"): "not a readable .npz file",
    }
    for path, message in cases.items():
        assert _plot(path, "--out", str(tmp_path / "figs")) == 2, path
        err = capsys.readouterr().err
        assert err.startswith("ehs-rt plot: ") and message in err, (path, err)
    assert not (tmp_path / "figs").exists()


def test_overruns_are_the_schedulers(config, tmp_path):
    # A real-time run on this noisy machine: whatever the overruns, the figure's count is
    # the scheduler's (the last cycle's own overrun cannot show in the file).
    opts = runtime.RunOptions(case="sine", controller="pid_rise", backend="virtual",
                              channel="plot-realtime", duration_s=1.0, progress=False,
                              announce=False, run_dir=str(tmp_path))
    outcome = runtime.run(config, opts)
    run = plot.load_run(tmp_path)
    n = plot.overrun_rows(run).size
    assert outcome.timing["overruns"] - 1 <= n <= outcome.timing["overruns"]


def test_the_fault_state_telemetry_has_the_positions_still_measured(faulted):
    outcome, run_dir = faulted
    (fault,) = outcome.faults
    data = read_telemetry(run_dir / runtime.TELEMETRY_FILE)
    after = data["time_s"] > fault["time_s"]
    # Position 2 frames keep coming after position 1's stop: the plant is still measured.
    assert np.isfinite(data["position2_m"][after]).all()


@pytest.mark.parametrize(("file_format", "magic"), [("svg", b"<?xml"), ("pdf", b"%PDF")])
def test_vector_formats(faulted, tmp_path, capsys, file_format, magic):
    _outcome, run_dir = faulted
    assert cli.main(["plot", str(run_dir), "--out", str(tmp_path), "--format",
                     file_format]) == 0
    printed = capsys.readouterr().out.split()
    assert printed == [str(tmp_path / f"run-{name}.{file_format}") for name in plot.FIGURES]
    for path in printed:
        with open(path, "rb") as f:
            assert f.read(len(magic)) == magic


def _limit(ax, label: str) -> tuple[list[float], list[str]]:
    """The values a limit is drawn at on ``ax``, and its off-the-scale notes."""
    drawn = sorted(ln.get_ydata()[0] for ln in ax.lines if ln.get_gid() == f"limit:{label}")
    notes = [t.get_text() for t in ax.texts
             if t.get_gid() == "limit-note" and t.get_text().startswith(f"{label} at ")]
    return drawn, notes


def test_the_limits_are_drawn_where_they_concern_a_panel(config, faulted):
    _outcome, run_dir = faulted
    run = plot.load_run(run_dir)
    limits = plot.Limits.from_config(config)
    figs = plot.build_figures(run, config.runtime.windows_s, limits)
    try:
        def values(name: str, label: str) -> set[float]:
            """Drawn or named off the scale: every value once."""
            drawn, notes = _limit(figs[name].axes[0], label)
            named = {float(v) for note in notes
                     for v in note.split(" at ")[1].split(" (")[0].split(", ")}
            assert not set(drawn) & named
            return set(drawn) | named

        assert values("commands", "valve limit ±V") == {-10.0, 10.0}
        assert values("commands", "uf3_limit_v") == {-5.0, 5.0}
        assert values("positions", "soft stroke limit") == {config.safety.soft_stroke_min_m,
                                                            config.safety.soft_stroke_max_m}
        assert values("pressures", "pressure_max_pa") == {6.5}
        assert values("pressures", "supply P_s") == {7.0}
        # The 2 s run's sync error is a fraction of sync_error_max_m's 5 mm: named in a
        # corner, not drawn (the curve would be a flat line at that scale).
        assert _limit(figs["sync"].axes[0], "sync_error_max_m") == (
            [], ["sync_error_max_m at -5, 5 (off the scale)"])
        assert figs["sync"].axes[0].get_ylim()[1] < 5.0
        # Notes on one axes are stacked, not drawn over each other.
        heights = [t.get_position()[1] for ax in figs["summary"].axes for t in ax.texts
                   if t.get_gid() == "limit-note"]
        for ax in figs["summary"].axes:
            ys = [t.get_position()[1] for t in ax.texts if t.get_gid() == "limit-note"]
            assert len(ys) == len(set(ys))
        assert heights
    finally:
        for fig in figs.values():
            plt.close(fig)
    # Without limits (the default of build_figures), no limit line at all.
    bare = plot.build_figures(run, config.runtime.windows_s)
    try:
        assert not any(ln.get_gid() for fig in bare.values() for ax in fig.axes
                       for ln in ax.lines)
    finally:
        for fig in bare.values():
            plt.close(fig)
