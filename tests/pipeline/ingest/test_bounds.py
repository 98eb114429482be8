"""Memory and time bounded by what an upload needs, not by its size (issue 13, item 4).

The large cases are measured by ``benchmarks/performance/bench_bounds.py``; here each
bound is shown on small inputs with the cap lowered, and by counting the bytes the parsers
actually read.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import Rejected
from pipeline.formats import gnsslogger, source, tables
from pipeline.formats.source import Upload
from tests.pipeline.ingest.conftest import copy_upload

HEADER_ROW = "time,z,y,x\n"
ROWS = "".join(f"17000000000{i:08d},0.1,0.2,9.8\n" for i in range(2000))


@pytest.fixture
def bytes_read(monkeypatch) -> list[int]:
    """Every byte any parser reads from an upload's members, counted."""
    counted = [0]
    opened = Upload.stream

    class Counting:
        def __init__(self, fh) -> None:
            self._fh = fh

        def read(self, n=-1):
            data = self._fh.read(n)
            counted[0] += len(data)
            return data

        def __getattr__(self, name):
            return getattr(self._fh, name)

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._fh.close()

    monkeypatch.setattr(
        Upload, "stream", lambda self, name, native=False: Counting(opened(self, name))
    )
    return counted


def _sensorlogger_zip(path: Path, acc_header: str, acc_rows: int) -> Path:
    """A Sensor Logger zip whose accelerometer member holds ``acc_rows`` x 2000 rows."""
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("Metadata.csv", "device name,recording epoch time\nPixel,1700000000000\n")
        zf.writestr(
            "Location.csv",
            "time,speed,speedAccuracy,horizontalAccuracy,latitude,longitude\n"
            "1700000000000000000,10,0.5,5,48.1,11.5\n",
        )
        zf.writestr("GyroscopeUncalibrated.csv", HEADER_ROW + ROWS)
        with zf.open("AccelerometerUncalibrated.csv", "w") as fh:
            fh.write(acc_header.encode())
            for _ in range(acc_rows):
                fh.write(ROWS.encode())
    return path


def test_a_missing_column_is_found_from_the_header_alone(tmp_path, ws, bytes_read):
    (tmp_path / "inbox").mkdir()
    up = _sensorlogger_zip(tmp_path / "inbox" / "bomb.zip", "time,z,y\n", 400)  # ~30 MB
    member = Upload.open(up).size("AccelerometerUncalibrated.csv")
    (res,) = ws.ingest(up)
    assert (res.status, res.reason_code) == ("quarantined", "missing_field"), res.reason
    assert "AccelerometerUncalibrated.csv" in res.reason and "'x'" in res.reason
    assert member > 20 << 20
    assert bytes_read[0] < 1 << 20  # the header's 64 KiB, a few times: not the member


def test_a_table_longer_than_the_cap_stops_there(tmp_path, ws, bytes_read, monkeypatch):
    monkeypatch.setattr(tables, "MAX_ROWS", 100_000)
    monkeypatch.setattr(tables, "BLOCK", 1 << 20)  # the reader reads some blocks ahead
    monkeypatch.setattr(tables, "THREADED_BYTES", 1 << 20)  # a large member: serial
    (tmp_path / "inbox").mkdir()
    up = _sensorlogger_zip(tmp_path / "inbox" / "long.zip", HEADER_ROW, 1600)  # 3.2M rows
    member = Upload.open(up).size("AccelerometerUncalibrated.csv")
    (res,) = ws.ingest(up)
    assert (res.status, res.reason_code) == ("quarantined", "too_long"), res.reason
    assert "AccelerometerUncalibrated.csv" in res.reason and "100000 rows" in res.reason
    # read up to the cap (plus the blocks read ahead), not the whole member
    assert bytes_read[0] < member / 2


def test_rows_that_cannot_be_repaired_stop_the_read_early(monkeypatch):
    """With more bad rows than 1 % of the cap, no later rows could make the file
    acceptable: the verdict comes at once."""
    monkeypatch.setattr(tables, "MAX_ROWS", 10_000)
    cols = tables.Columns("acc.csv", ["x"])
    cols.add({"x": np.zeros(50)}, 50, 0)
    cols.add({}, 100, 100)  # 100 bad rows = 1 % of the cap
    with pytest.raises(Rejected) as err:
        cols.add({}, 1, 1)
    assert err.value.code == "malformed_rows"


def test_a_plain_file_over_the_cap_is_too_large(tmp_path, ws, monkeypatch):
    monkeypatch.setattr(source, "MAX_MEMBER_BYTES", 1000)
    (tmp_path / "inbox").mkdir()
    big = tmp_path / "inbox" / "big_gnss_log.txt"
    big.write_bytes(b"x" * 1001)
    (res,) = ws.ingest(big)
    assert (res.status, res.reason_code) == ("quarantined", "too_large"), res.reason
    assert "1001 bytes" in res.reason and "at most 1000" in res.reason
    kept = ws.quarantine / res.upload_hash / "original" / big.name
    assert kept.read_bytes() == big.read_bytes()  # the original bytes are kept


def test_a_folder_over_the_total_cap_is_too_large(sim_inboxes, tmp_path, ws, monkeypatch):
    src = next(p for p in sim_inboxes["canonical"].iterdir() if p.is_dir())
    up = copy_upload(src, tmp_path / "inbox")
    total = sum(f.stat().st_size for f in up.iterdir())
    monkeypatch.setattr(source, "MAX_UPLOAD_BYTES", total - 1)
    (res,) = ws.ingest(up)
    assert (res.status, res.reason_code) == ("quarantined", "too_large"), res.reason
    assert f"{total} bytes in all" in res.reason


def test_metadata_is_read_whole_only_when_small(sim_inboxes, tmp_path, ws, monkeypatch):
    monkeypatch.setattr(source, "MAX_WHOLE_BYTES", 10)
    src = next(p for p in sim_inboxes["canonical"].iterdir() if p.is_dir())
    up = copy_upload(src, tmp_path / "inbox")
    (res,) = ws.ingest(tmp_path / "inbox")  # in an inbox, a folder is one upload
    assert (res.status, res.reason_code) == ("quarantined", "unknown_format"), res.reason
    with pytest.raises(Rejected) as err:
        Upload.open(up).read("metadata.json")
    assert err.value.code == "too_large" and "metadata.json" in str(err.value)


def test_a_gnsslogger_log_parses_the_same_in_any_chunk_size(sim_inboxes, monkeypatch):
    """The log streams in pieces cut at line ends: tiny pieces (every record type split
    across many of them) give exactly the recording that one piece gives."""
    log = next(sim_inboxes["gnsslogger"].glob("*_gnss_log_*.txt"))
    whole_size = log.stat().st_size
    monkeypatch.setattr(gnsslogger, "CHUNK", whole_size + 1)
    whole = gnsslogger.read(Upload.open(log))
    monkeypatch.setattr(gnsslogger, "CHUNK", 4099)  # a prime: cuts land mid-line
    pieces = gnsslogger.read(Upload.open(log))
    for name in ("acc", "gyro", "mag"):
        a, b = getattr(whole, name), getattr(pieces, name)
        assert len(a) > 1000
        np.testing.assert_array_equal(a.t_ns, b.t_ns)
        np.testing.assert_array_equal(a.xyz, b.xyz)
    np.testing.assert_array_equal(whole.gnss.t_ns, pieces.gnss.t_ns)
    np.testing.assert_array_equal(whole.gnss.speed, pieces.gnss.speed)
    assert whole.dropped == pieces.dropped
    assert whole.start_utc_ms == pieces.start_utc_ms


def test_a_gnsslogger_log_is_read_in_bounded_pieces(sim_inboxes, bytes_read, monkeypatch):
    """No piece of the log larger than CHUNK is ever asked for (the whole log never sits
    in memory as text)."""
    log = next(sim_inboxes["gnsslogger"].glob("*_gnss_log_*.txt"))
    asked: list[int] = []
    chunks = gnsslogger._chunks

    def spy(fh, size):
        for piece in chunks(fh, size):
            asked.append(len(piece))
            yield piece

    monkeypatch.setattr(gnsslogger, "CHUNK", 1 << 16)
    monkeypatch.setattr(gnsslogger, "_chunks", spy)
    rec = gnsslogger.read(Upload.open(log))
    assert len(rec.acc) > 1000
    assert len(asked) > 10 and max(asked) <= 2 * (1 << 16)
    assert sum(asked) == log.stat().st_size


def test_the_records_kept_from_a_piece_hold_none_of_its_text():
    """What a piece of the log leaves behind (its Fix rows, possibly none) owns its own
    bytes: pieces without a Fix record must not keep their 16 MiB alive until the end."""
    from pipeline.formats.tables import lines

    text = b"".join(b"Accel,%d,1,2,3\n" % i for i in range(5000))
    log = gnsslogger._Log(lines(text, "log.txt"))
    none = log.rows("Fix")
    assert len(none) == 0 and sum(b.size for b in none.buffers() if b is not None) <= 64
    assert len(log.rows("Accel")) == 5000
