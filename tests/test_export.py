"""`ehs-rt export` of a 10 s real-time virtual run, read back by each format's own tools
(pandas / pyarrow, csv, mcap, asammdf); the run's metadata in the telemetry file (and in
plot's summary); the refusals: missing, corrupt, cut RUN, an output in the way, no library."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import ehs_rt
from ehs_rt import ehst, runtime
from ehs_rt.apps import cli, export, plot
from ehs_rt.config import load_config
from ehs_rt.config.schema import plain
from ehs_rt.telemetry import CHUNK_HEADER_BYTES

pytestmark = pytest.mark.slow

OVERRIDES = ("safety.max_stall_s=1.0", "runtime.rate_hz=200")  # a loaded machine may stall


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """A 10 s real-time run of the virtual backend with its CAN recording."""
    base = tmp_path_factory.mktemp("export")
    run_dir, frames = base / "run", base / "frames.log"
    argv = ["run", "--backend", "virtual", "--duration", "10", "--quiet",
            "--channel", f"export-{base.name}", "--run-dir", str(run_dir),
            "--record", str(frames)]
    for override in OVERRIDES:
        argv += ["--set", override]
    before_s = time.time()
    out = subprocess.run([sys.executable, "-m", "ehs_rt.apps.cli", *argv],
                         capture_output=True, text=True, timeout=300)
    after_s = time.time()
    assert out.returncode == 0, out.stderr
    return run_dir, frames, argv, (before_s, after_s)


@pytest.fixture(scope="module")
def data(recorded):
    run_dir, *_ = recorded
    return ehst.read_telemetry(run_dir / runtime.TELEMETRY_FILE)


def _export(tmp_path: Path, run: Path, fmt: str, *extra: str) -> Path:
    out = tmp_path / f"out.{fmt}"
    assert cli.main(["export", str(run), "--format", fmt, "--out", str(out), *extra]) == 0
    return out


def _expected_columns(data: ehst.TelemetryData) -> list[str]:
    names = ["cycle"]
    for name in data.columns:
        names.append(name)
        names += {"state": ["state_name"], "fault_code": ["fault"]}.get(name, [])
    return names


def test_the_run_records_where_when_and_how_it_ran(recorded, data):
    _run_dir, frames, argv, (before_s, after_s) = recorded
    assert data.version == ehst.FORMAT_VERSION == 2 and not data.truncated
    run = data.run
    assert before_s <= run["start_unix_s"] <= after_s
    assert run["start_utc"].endswith("+00:00")
    assert run["host"] == socket.gethostname()
    assert run["ehs_rt_version"] == ehs_rt.__version__
    assert run["command"] == ["ehs-rt", *argv]
    assert run["record_file"] == str(frames) and run["backend"] == "virtual"
    assert run["overrides"] == list(OVERRIDES)
    # The complete effective config: every file, the --set applied, the gains' values.
    effective = json.loads(json.dumps(plain(load_config(overrides=OVERRIDES))))
    assert data.meta["config"] == effective
    assert data.meta["config"]["safety"]["max_stall_s"] == 1.0
    assert data.meta["config"]["gains"]["pid"]["kp_v_m"] > 0
    # The start is taken before the first cycle: the recording's first frame is later.
    first_frame_s = float(frames.read_text().split(")", 1)[0].lstrip("("))
    assert 0.0 <= first_frame_s - run["start_unix_s"] < 10.0


def test_plot_shows_the_metadata(recorded):
    run_dir, frames, _argv, _ = recorded
    text = plot.summary_text(plot.load_run(run_dir), ((0.0, 10.0),))
    run = plot.load_run(run_dir).meta["run"]
    assert f"on {socket.gethostname()}, ehs-rt {ehs_rt.__version__}" in text
    assert f"started {run['start_utc'][:19].replace('T', ' ')} UTC" in text
    assert f"CAN recording: {frames.name}" in text
    assert "command: ehs-rt run --backend virtual --duration 10" in text


def test_parquet_reads_in_pandas_with_every_column_and_the_metadata(recorded, data,
                                                                    tmp_path, capsys):
    import pandas as pd
    import pyarrow.parquet as pq

    run_dir, *_ = recorded
    out = _export(tmp_path, run_dir, "parquet")
    assert capsys.readouterr().out.split() == [str(out)]
    df = pd.read_parquet(out)
    assert list(df.columns) == _expected_columns(data) and len(df) == len(data)
    for name in data.columns:
        np.testing.assert_array_equal(df[name].to_numpy(dtype=float), data[name])
    np.testing.assert_array_equal(df["cycle"], data.row_index)
    assert set(df["state_name"]) == {"active"} and set(df["fault"]) == {""}
    meta = df.attrs["ehs_rt"]
    schema = pq.read_schema(out)
    assert json.loads(schema.metadata[b"ehs_rt"]) == meta
    assert meta["run"] == data.run and meta["config"] == data.meta["config"]
    assert meta["rows"] == len(data) and meta["units"]["p1_cyl1_pa"] == "Pa"
    assert schema.field("velocity2_m_s").metadata[b"unit"] == b"m/s"
    assert schema.field("work_s").metadata[b"unit"] == b"s"


def test_csv_has_a_line_per_cycle_and_its_metadata_beside_it(recorded, data, tmp_path):
    import pandas as pd

    run_dir, *_ = recorded
    out = _export(tmp_path, run_dir, "csv")
    df = pd.read_csv(out, keep_default_na=False, na_values=[""])
    assert list(df.columns) == _expected_columns(data) and len(df) == len(data)
    for name in data.columns:  # the shortest text of each double reads back exactly
        np.testing.assert_array_equal(df[name].to_numpy(dtype=float), data[name])
    meta = json.loads(out.with_name(out.name + ".json").read_text())
    assert meta["run"] == data.run and meta["columns"] == list(df.columns)


def test_mcap_has_a_channel_per_signal_group_and_a_message_per_cycle(recorded, data,
                                                                     tmp_path):
    from mcap.reader import make_reader

    run_dir, *_ = recorded
    out = _export(tmp_path, run_dir, "mcap")
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: summary.statistics.channel_message_counts[i]
                  for i, c in summary.channels.items()}
        assert topics == {f"/ehs_rt/{g}": len(data) for g in
                          ("reference", "cylinder1", "cylinder2", "force", "state", "timing")}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        (record,) = list(reader.iter_metadata())
        assert record.name == "ehs_rt" and record.metadata["host"] == socket.gethostname()
        assert json.loads(record.metadata["json"])["run"] == data.run
        seen: dict[str, set[str]] = {}
        start_s = data.run["start_unix_s"]
        timing = []
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            body = json.loads(message.data)
            k = body["cycle"] - int(data.row_index[0])
            assert message.log_time == round((start_s + data["time_s"][k]) * 1e9)
            assert body["time_s"] == data["time_s"][k]
            seen.setdefault(channel.topic, set()).update(body)
            props = json.loads(schema.data)["properties"]
            assert set(body) == set(props)
            if channel.topic == "/ehs_rt/timing":
                timing.append(body["period_s"])
    assert seen["/ehs_rt/cylinder1"] >= {"position1_m", "p2_cyl1_pa", "command1_v"}
    assert seen["/ehs_rt/state"] == {"cycle", "time_s", "state", "state_name", "fault_code",
                                     "fault"}
    every = set().union(*seen.values())
    assert every == set(_expected_columns(data))
    # NaN (the first cycle has no period yet) is JSON's null, which Foxglove reads.
    assert timing[0] is None and math.isnan(data["period_s"][0])


def test_mf4_reads_in_asammdf_with_units_states_and_metadata(recorded, data, tmp_path):
    from asammdf import MDF

    run_dir, *_ = recorded
    out = _export(tmp_path, run_dir, "mf4")
    mdf = MDF(out)
    try:
        # time_s is the group's master channel, which asammdf names "time".
        names = set(mdf.channels_db)
        assert names == set(_expected_columns(data)) - {"time_s", "state_name", "fault"} \
            | {"time"}
        for name in data.columns:
            signal = mdf.get("time" if name == "time_s" else name, raw=True)
            assert len(signal.samples) == len(data), name
            np.testing.assert_array_equal(signal.timestamps, data["time_s"])
        np.testing.assert_array_equal(mdf.get("position1_m").samples, data["position1_m"])
        assert mdf.get("position1_m").unit == "m" and mdf.get("command2_v").unit == "V"
        assert set(mdf.get("state").samples) == {b"active"}
        meta = json.loads(mdf.header.description)
        assert meta["run"] == data.run
        assert abs(mdf.header.start_time.timestamp() - data.run["start_unix_s"]) < 1e-3
    finally:
        mdf.close()


def test_an_existing_output_is_kept_unless_forced(recorded, tmp_path, capsys):
    run_dir, *_ = recorded
    out = tmp_path / "out.csv"
    out.write_text("keep me")
    assert cli.main(["export", str(run_dir), "--format", "csv", "--out", str(out)]) == 2
    assert "exists (use --force to overwrite it)" in capsys.readouterr().err
    assert out.read_text() == "keep me" and not out.with_name("out.csv.json").exists()
    assert cli.main(["export", str(run_dir), "--format", "csv", "--out", str(out),
                     "--force"]) == 0
    assert out.read_text().startswith("cycle,time_s,")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv", "out.csv.json"]


def test_the_default_output_is_beside_the_telemetry(recorded, tmp_path, capsys):
    run_dir, *_ = recorded
    copy = tmp_path / "run"
    copy.mkdir()
    (copy / runtime.TELEMETRY_FILE).write_bytes((run_dir / runtime.TELEMETRY_FILE).read_bytes())
    assert cli.main(["export", str(copy), "--format", "csv"]) == 0
    assert capsys.readouterr().out.split() == [str(copy / "telemetry.csv"),
                                               str(copy / "telemetry.csv.json")]


def test_a_run_file_that_cannot_be_exported(recorded, tmp_path, capsys):
    run_dir, *_ = recorded
    raw = (run_dir / runtime.TELEMETRY_FILE).read_bytes()
    (tmp_path / "junk.ehst").write_bytes(b"not telemetry at all")
    (tmp_path / "header.ehst").write_bytes(raw[: raw.find(b"TCHK")])
    (tmp_path / "empty.ehst").write_bytes(b"")
    cases = {tmp_path / "nope": "no such file or directory",
             tmp_path / "junk.ehst": "not an ehs-rt telemetry file",
             tmp_path / "header.ehst": "no rows: the run wrote its header",
             tmp_path / "empty.ehst": "empty file (0 bytes)"}
    for path, message in cases.items():
        assert cli.main(["export", str(path), "--format", "csv",
                         "--out", str(tmp_path / "x.csv")]) == 2
        err = capsys.readouterr().err
        assert err.startswith("ehs-rt export: ") and message in err, (path, err)
    assert not (tmp_path / "x.csv").exists()


def test_a_cut_file_exports_the_rows_it_has_and_says_so(recorded, data, tmp_path, capsys):
    import pandas as pd

    run_dir, *_ = recorded
    raw = (run_dir / runtime.TELEMETRY_FILE).read_bytes()
    last = raw.rfind(b"TCHK")
    cut = tmp_path / "cut.ehst"
    cut.write_bytes(raw[: last + CHUNK_HEADER_BYTES + 8])  # inside the last chunk's rows
    kept = ehst.read_telemetry(cut)
    assert kept.truncated and 0 < len(kept) < len(data)
    out = _export(tmp_path, cut, "parquet")
    assert "truncated file" in capsys.readouterr().err
    df = pd.read_parquet(out)
    assert len(df) == len(kept)
    assert df.attrs["ehs_rt"]["truncated"] is True
    assert df.attrs["ehs_rt"]["lost_rows"] == len(data) - len(kept)


def test_a_missing_library_names_the_extra(recorded, tmp_path, capsys, monkeypatch):
    run_dir, *_ = recorded
    for fmt, library in (("parquet", "pyarrow"), ("mcap", "mcap"), ("mf4", "asammdf")):
        monkeypatch.setitem(sys.modules, library, None)  # import raises ImportError
        assert cli.main(["export", str(run_dir), "--format", fmt,
                         "--out", str(tmp_path / f"x.{fmt}")]) == 2
        err = capsys.readouterr().err
        assert f"--format {fmt} needs {library}" in err
        assert "pip install 'ehs-rt[export]'" in err
    assert not list(tmp_path.iterdir())


def test_a_long_export_shows_its_progress(recorded, data, tmp_path, capsys, monkeypatch):
    run_dir, *_ = recorded
    monkeypatch.setattr(export, "PROGRESS_MIN_ROWS", 1)
    monkeypatch.setattr(export, "BLOCK_ROWS", 100)
    _export(tmp_path, run_dir, "mcap")
    err = capsys.readouterr().err
    assert f"export mcap: [{'#' * 30}] {len(data)}/{len(data)} rows" in err
    _export(tmp_path, run_dir, "csv", "--quiet", "--force")
    assert "export csv" not in capsys.readouterr().err


def test_a_version_1_file_exports_without_run_metadata(data, tmp_path):
    from mcap.reader import make_reader

    from ehs_rt.telemetry import TelemetryRing, TelemetryWriter

    old = tmp_path / "old.ehst"
    ring = TelemetryRing(data.columns, capacity_rows=len(data))
    meta = {k: v for k, v in data.meta.items() if k not in ("run", "config")}
    with TelemetryWriter(ring, old, meta=meta, start=False) as writer:
        for row in data.rows:
            ring.push(row)
        writer.write_pending()
    raw = bytearray(old.read_bytes())  # the header as version 1 wrote it
    _, json_len, _ = ehst.FILE_HEADER.unpack_from(raw)
    header = json.loads(raw[ehst.FILE_HEADER.size:ehst.FILE_HEADER.size + json_len])
    header["version"] = 1
    text = json.dumps(header).encode()
    old.write_bytes(ehst.FILE_HEADER.pack(ehst.FILE_MAGIC, len(text),
                                          __import__("zlib").crc32(text)) + text
                    + raw[ehst.FILE_HEADER.size + json_len:])
    out = _export(tmp_path, old, "mcap")
    with open(out, "rb") as f:
        reader = make_reader(f)
        (record,) = list(reader.iter_metadata())
        meta = json.loads(record.metadata["json"])
        assert meta["source_format_version"] == 1 and "run" not in meta
        first = next(iter(reader.iter_messages()))[2]
        assert first.log_time == round(data["time_s"][0] * 1e9)  # no start: from 0


def test_an_npz_exports_its_telemetry_columns(tmp_path, capsys):
    import pandas as pd

    from ehs_rt.record import TEL_COLUMNS

    npz = tmp_path / "sim.npz"
    assert cli.main(["simulate", "--case", "sine", "--controller", "pid", "--duration", "1",
                     "--out", str(npz)]) == 0
    out = _export(tmp_path, npz, "parquet")
    assert ".npz: the TEL columns only" in capsys.readouterr().err
    df = pd.read_parquet(out)
    arrays = np.load(npz)
    assert list(df.columns) == list(TEL_COLUMNS) and len(df) == len(arrays["time_s"])
    assert df.attrs["ehs_rt"]["controller"] == "pid"
    assert df.attrs["ehs_rt"]["source_kind"] == "npz"


def test_an_export_that_fails_leaves_nothing(recorded, tmp_path, capsys, monkeypatch):
    run_dir, *_ = recorded

    def interrupted(table, path, progress):
        path.write_text("half a file")
        raise KeyboardInterrupt

    monkeypatch.setitem(export.WRITERS, "csv", interrupted)
    assert cli.main(["export", str(run_dir), "--format", "csv",
                     "--out", str(tmp_path / "x.csv")]) == 130
    assert "interrupted" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
