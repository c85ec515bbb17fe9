"""Long runs: the telemetry and the recording rotate without losing a row or a frame, the
storage caps delete the oldest, run directories are named by their start, and the readers
read a rotated run as one (ehs_rt/storage.py, ehs_rt/ehst.py, drivers/recorder.py)."""

from __future__ import annotations

import json
import os
import re
import shutil

import can
import numpy as np
import pytest

from ehs_rt import runtime
from ehs_rt.apps.cli import main
from ehs_rt.apps.monitor import read_log
from ehs_rt.apps.runfile import RunFileError, load_run
from ehs_rt.config import ConfigError, load_config
from ehs_rt.drivers.recorder import read_recording, recording_parts, run_recording
from ehs_rt.ehst import PartGapError, part_info, part_path, part_paths, read_parts, read_telemetry
from ehs_rt.record import TEL_COLUMNS
from ehs_rt.storage import StorageCaps, new_run_dir, run_dir_name, tree_bytes

CYCLES = 1200  # 6 s of lockstep at 200 Hz
TINY = ["runtime.storage.telemetry_rotate_bytes=60e3",
        "runtime.storage.recording_rotate_bytes=80e3"]


def _run(tmp_path, name: str, overrides: list[str], cycles: int = CYCLES,
         record_path: str | None = "frames.log") -> runtime.RunResult:
    config = load_config(overrides=overrides)
    opts = runtime.RunOptions(case="sine", backend="virtual",
                              channel=f"rot-{tmp_path.name}-{name}", lockstep=True,
                              duration_s=cycles * config.period_s, progress=False,
                              announce=False, record_path=record_path,
                              runs_dir=str(tmp_path / name))
    return runtime.run(config, opts)


def _frames(path) -> list[tuple[int, bytes, bool]]:
    return [(m.arbitration_id, bytes(m.data), m.is_error_frame) for m in read_recording(path)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """The same lockstep run twice: rotating at tiny sizes, and in one file each."""
    tmp = tmp_path_factory.mktemp("rot")
    return _run(tmp, "rotated", TINY), _run(tmp, "plain", [])


def test_a_rotated_run_has_every_row_once_with_consecutive_cycles(runs):
    rotated, plain = runs
    run_dir = rotated.run_dir
    parts = part_paths(os.path.join(run_dir, runtime.TELEMETRY_FILE))
    assert len(parts) == rotated.storage["telemetry_parts"] >= 4  # rotated several times
    assert parts[-1].name == runtime.TELEMETRY_FILE
    assert parts[0].name == "telemetry.part0000.ehst"
    # Each part alone: a complete file with the run's header, its number and first row.
    first_rows, run_ids, total = [], set(), 0
    for number, path in enumerate(parts):
        alone = read_telemetry(path)
        assert not alone.truncated and len(alone) > 0
        part, first_row, run_id = part_info(alone)
        assert part == number and first_row == int(alone.row_index[0]) == total
        assert alone.meta["case"] == "sine" and alone.run["host"]
        assert alone.meta["config"]["runtime"]["storage"]["telemetry_rotate_bytes"] == 60e3
        first_rows.append(first_row)
        run_ids.add(run_id)
        total += len(alone)
    assert len(run_ids) == 1
    # Read as one: every cycle once, in order, the same rows as the unrotated run's.
    joined = read_parts(run_dir)
    assert len(joined) == total == rotated.cycles == plain.cycles == CYCLES
    np.testing.assert_array_equal(joined.row_index, np.arange(CYCLES))
    assert joined.missing_rows == 0 and not joined.truncated
    whole = read_parts(plain.run_dir)
    assert len(whole.parts) == 1
    n_tel = len(TEL_COLUMNS)
    np.testing.assert_array_equal(joined.rows[:, :n_tel], whole.rows[:, :n_tel])


def test_the_recording_parts_hold_the_frames_of_one_unrotated_recording(runs):
    rotated, plain = runs
    parts = recording_parts(rotated.record_path)
    assert len(parts) == rotated.storage["recording_parts"] >= 4
    assert [p.name for p in parts[:2]] == ["frames.part0000.log", "frames.part0001.log"]
    assert parts[-1].name == "frames.log" and len(recording_parts(plain.record_path)) == 1
    frames, one = _frames(rotated.record_path), _frames(plain.record_path)
    assert len(frames) == rotated.storage["recording_frames"] == len(one)
    assert frames == one  # count and content, in order
    assert rotated.recording_lost == rotated.telemetry_lost == 0
    # What each rotation says it closed is what its part holds, alone.
    for rotation, part in zip(rotated.storage["recording_rotations"], parts, strict=False):
        assert rotation["path"] == str(part)
        assert rotation["frames"] == sum(1 for _ in can.LogReader(str(part)))


def test_the_readers_read_a_rotated_run_as_one(runs, tmp_path, capsys):
    rotated, _plain = runs
    run_dir = rotated.run_dir
    for given in (run_dir, part_path(os.path.join(run_dir, runtime.TELEMETRY_FILE), 0)):
        run = load_run(given)
        assert len(run) == CYCLES and run.missing_rows == 0
        assert any("rotated parts read as one run" in note for note in run.notes)
    out = tmp_path / "run.csv"
    assert main(["export", str(run_dir), "--format", "csv", "--out", str(out)]) == 0
    assert len(out.read_text().splitlines()) == CYCLES + 1  # the header line
    assert main(["plot", str(run_dir), "--out", str(tmp_path / "fig")]) == 0
    # The monitor's replay of the run directory: every frame of every part, in order.
    assert run_recording(run_dir).name == "frames.log"
    assert len(list(read_log(run_dir))) == rotated.storage["recording_frames"]
    assert main(["monitor", "--replay", run_dir, "--once"]) == 0
    assert f"frames {rotated.storage['recording_frames']}," in capsys.readouterr().out


def test_a_part_missing_between_two_others_is_an_error_that_names_it(runs, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(runs[0].run_dir, copy)
    (copy / "telemetry.part0001.ehst").unlink()
    with pytest.raises(PartGapError, match=r"part 1 of the run missing between "
                                           r"telemetry\.part0000\.ehst"):
        read_parts(copy)
    with pytest.raises(RunFileError, match="part 1 of the run missing"):
        load_run(copy)
    # The first parts deleted (as the cap does): the rest still reads, and says so.
    (copy / "telemetry.part0000.ehst").unlink()
    run = load_run(copy / "telemetry.part0002.ehst")
    assert run.row_index[0] > 0 and run.missing_rows == 0
    assert any("parts 0 to 1 are not here" in note for note in run.notes)


@pytest.mark.parametrize(("record_path", "cap"), [("frames.log", 400e3), (None, 300e3)])
def test_the_run_cap_deletes_the_oldest_parts_and_keeps_the_total(tmp_path, record_path, cap):
    # With the recording, which of its parts and the telemetry's are the oldest closed ones
    # depends on how far the recorder's thread has come; without it, only telemetry parts
    # can go.
    outcome = _run(tmp_path, "capped", [*TINY, f"runtime.storage.max_run_bytes={cap}"],
                   record_path=record_path)
    deleted = outcome.storage["deleted"]
    assert deleted, "the cap deleted nothing: the run did not exceed it"
    assert tree_bytes(tmp_path / "capped") <= cap
    names = [os.path.basename(d["path"]) for d in deleted]
    # Oldest first, each part at most once, never a file being written.
    tel = [n for n in names if n.startswith("telemetry")]
    assert tel == sorted(tel) and len(set(names)) == len(names)
    assert "telemetry.ehst" not in names and "frames.log" not in names
    assert all(d["cap"] == "max_run_bytes" and "the oldest closed part deleted" in d["reason"]
               for d in deleted)
    # Nothing lost but what the cap deleted: the rest joins, consecutive, to the last cycle.
    joined = read_parts(outcome.run_dir)
    assert joined.first_part == len(tel) and joined.missing_rows == 0
    if record_path is None:
        assert tel, "no telemetry part deleted: the run did not exceed the cap with them"
    assert int(joined.row_index[-1]) == outcome.cycles - 1
    rows_deleted = sum(r["rows"] for r in outcome.storage["telemetry_rotations"]
                       if r["path"] in {d["path"] for d in deleted})
    assert int(joined.row_index[0]) == rows_deleted


def test_the_state_cap_deletes_the_oldest_runs_never_this_one(tmp_path):
    state = tmp_path / "runs"
    olds = []
    for n, stamp in enumerate(("20260101T000000Z", "20260102T000000Z", "20260103T000000Z")):
        d = state / stamp
        d.mkdir(parents=True)
        (d / "telemetry.ehst").write_bytes(b"x" * 100_000)
        olds.append(d)
        os.utime(d, (1e9 - n, 1e9 - n))  # mtimes in the other order: the name decides
    current = new_run_dir(state, 1.8e9)
    (current / "telemetry.ehst").write_bytes(b"y" * 150_000)
    said = []
    caps = StorageCaps(current, 0, state, 300_000, warn=lambda event, **v: said.append((event, v)))
    caps.current("telemetry", current / "telemetry.ehst")
    done = caps.enforce("test")
    assert [os.path.basename(d["path"]) for d in done] == ["20260101T000000Z",
                                                           "20260102T000000Z"]
    assert not olds[0].exists() and not olds[1].exists() and olds[2].exists()
    assert current.exists() and tree_bytes(state) <= 300_000
    assert [e for e, _ in said] == ["storage_deleted"] * 2
    assert all(v["reason"].startswith("max_total_bytes 300000: ") for _, v in said)
    assert [v["total_bytes"] for _, v in said] == [350_000, 250_000]  # after each


def test_run_directories_are_named_by_their_start_and_invocation(tmp_path, monkeypatch):
    assert run_dir_name(1798167000.0) == "20261225T025000Z"
    assert run_dir_name(1798167000.0, "abc123") == "20261225T025000Z-abc123"
    first = new_run_dir(tmp_path, 1798167000.0)
    assert new_run_dir(tmp_path, 1798167000.0).name == first.name + ".1"
    monkeypatch.setenv("INVOCATION_ID", "0123456789abcdef0123456789abcdef")
    outcome = _run(tmp_path, "state", [], cycles=100, record_path=None)
    name = os.path.basename(outcome.run_dir)
    assert re.fullmatch(r"\d{8}T\d{6}Z-0123456789abcdef0123456789abcdef", name)
    assert os.path.dirname(outcome.run_dir) == str(tmp_path / "state")


def test_run_with_runs_dir_puts_a_relative_record_into_the_run_directory(tmp_path, capsys):
    metrics = tmp_path / "m.json"
    status = main(["run", "--backend", "virtual", "--lockstep", "--duration", "1", "--quiet",
                   "--channel", f"rot-cli-{tmp_path.name}", "--runs-dir", str(tmp_path / "s"),
                   "--record", "frames.log", "--metrics-json", str(metrics)])
    assert status == 0
    figures = json.loads(metrics.read_text())
    run_dir = figures["run_dir"]
    assert figures["record_path"] == os.path.join(run_dir, "frames.log")
    assert sorted(os.listdir(run_dir)) == ["frames.log", "telemetry.ehst"]
    assert f"telemetry written to {run_dir}/telemetry.ehst" in capsys.readouterr().err


def test_a_cap_the_rotation_cannot_keep_is_refused():
    with pytest.raises(ConfigError, match=r"storage\.max_run_bytes: expected at least twice"):
        load_config(overrides=[*TINY, "runtime.storage.max_run_bytes=200e3"])
    with pytest.raises(ConfigError, match="a cap needs telemetry_rotate_bytes"):
        load_config(overrides=["runtime.storage.telemetry_rotate_bytes=0",
                               "runtime.storage.max_total_bytes=1e9"])


def test_a_short_realtime_soak_rotates_without_losing_a_row_or_a_frame(tmp_path, capsys):
    """bench --soak --soak-rotate in real time (the 30 min check of docs/operator.md, short):
    the figures it checks, not its timing goals (a shared machine)."""
    out = tmp_path / "soak.json"
    main(["bench", "--soak", "--soak-duration", "8", "--soak-window", "4", "--soak-rotate",
          "0.15e6", "--soak-cap", "0.8e6", "--set", "safety.max_stall_s=1.0",
          "--soak-json", str(out)])
    r = json.loads(out.read_text())["rotation"]
    assert r["rotations"] >= 3 and r["telemetry_parts"] >= 2 and r["recording_parts"] >= 2
    assert r["rows_lost"] == 0 and r["rows_consecutive"]
    assert r["rows_read"] + r["rows_in_deleted_parts"] == r["cycles"] > 0
    assert r["frames_lost"] == 0 and r["recording_lost"] == 0 and r["telemetry_lost"] == 0
    assert r["frames_read"] + r["frames_in_deleted_parts"] == r["frames_written"] > 0
    assert r["sync_counter_skips"] <= r["missed_cycles"]
    assert 0 < r["run_dir_bytes_max_sampled"] <= r["cap_bytes"]
    assert r["cycles_near_rotations"] > 0  # the longest cycle near them is measured
    assert "rotation check:" in capsys.readouterr().out
