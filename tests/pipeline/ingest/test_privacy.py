"""No raw identifier, device model or coordinate reaches the lake."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq
import pytest

from tests.pipeline.ingest.conftest import simulate


def _needles(inboxes, real_sensorlogger) -> tuple[set[str], np.ndarray]:
    """Every identifying string and every coordinate of the inputs."""
    strings: set[str] = set()
    coords = []
    for inbox in inboxes:
        for meta in inbox.glob("*/metadata.json"):
            m = json.loads(meta.read_text())
            strings |= {
                m["driver"]["id"],
                m["driver"]["email"],
                m["driver"]["phone"],
                m["device"]["id"],
                m["device"]["model"],
                m["recording"]["timezone"],
            }
            g = pacsv.read_csv(meta.parent / "gnss.csv").to_pydict()
            coords += [g["latitude_deg"], g["longitude_deg"]]
        for env in inbox.glob("*.upload.json"):
            e = json.loads(env.read_text())
            strings |= {e["driver_id"], e["driver_email"], e["device_id"]}
            strings.add(e["upload"].split("_")[0].split("-")[0])  # the user handle
        for log in inbox.glob("*.txt"):
            head = log.read_text()[:2000]
            strings.add(head.split("Model: ")[1].splitlines()[0].strip())
        for loc in inbox.glob("*/Location.csv"):
            g = pacsv.read_csv(loc).to_pydict()
            coords += [g["latitude"], g["longitude"]]
        for meta in inbox.glob("*/Metadata.csv"):
            header, values = meta.read_text().splitlines()[:2]
            m = dict(zip(header.split(","), values.split(","), strict=False))
            strings |= {m["device name"], m["device id"]}
    return {s for s in strings if s and len(s) >= 4}, np.concatenate(coords)


def test_lake_holds_no_identifier_model_or_coordinate(sim_inboxes, real_data, tmp_path, ws):
    zips = simulate(tmp_path / "zips", "sensorlogger", drivers=1, hours=0.06, seed=3, as_zip=True)
    real = real_data / "sensorlogger" / "android_s24_test_car"
    # quarantined uploads too: their reasons must not carry the (personal) upload names
    broken = tmp_path / "broken"
    broken.mkdir()
    log = next(sim_inboxes["gnsslogger"].glob("*.txt"))
    (broken / log.name).write_bytes(log.read_bytes()[:3000])  # header only: no records
    (broken / "jane.doe@example.com_trip.zip").write_bytes(b"PK\x03\x04 broken")
    results = ws.ingest(*sim_inboxes.values(), zips, real, broken)
    quarantined = [r for r in results if r.status == "quarantined"]
    assert len(quarantined) == 2 and any(r.path.name in r.reason for r in quarantined)
    assert sum(r.status == "ingested" for r in results) >= 7
    strings, coords = _needles([*sim_inboxes.values(), real.parent], real)
    strings |= {"jane.doe@example.com", log.name}
    assert any("@" in s for s in strings) and "SM-S926U1" in strings and len(coords) > 1000
    files = sorted(ws.lake.root.rglob("*.parquet"))  # data files and log checkpoints
    assert len(files) > 5
    for f in files:
        table = pq.read_table(f)
        meta = json.dumps(
            {k.decode(): v.decode() for k, v in (table.schema.metadata or {}).items()}
        )
        for col, arr in _leaves(table):
            if str(arr.type) in ("string", "large_string", "string_view"):
                values = set(arr.to_pylist())
                text = "\n".join(v for v in values if v)
                for s in strings:
                    assert s not in text, f"{s!r} found in {f.name}:{col}"
            elif str(arr.type).startswith(("float", "double")):
                v = arr.to_numpy(zero_copy_only=False)
                v = v[np.isfinite(v)]
                if v.size:  # no column of values within ~1 m of the input coordinates
                    near = np.isin(np.round(v, 5), np.round(coords, 5))
                    assert near.mean() < 1e-3, f"coordinate-like values in {f.name}:{col}"
        for s in strings:
            assert s not in meta
    logs = sorted(ws.lake.root.rglob("_delta_log/*.json"))  # commits: stats, metadata
    assert logs
    for f in logs:
        text = f.read_text()
        for s in strings:
            assert s not in text, f"{s!r} found in {f}"
    # file and folder names in the lake are the table format's, never upload names
    for f in ws.lake.root.rglob("*"):
        rel = str(f.relative_to(ws.lake.root))
        assert not any(s in rel for s in strings), rel


def _leaves(table: pa.Table):
    """(name, array) of every leaf column, struct fields flattened (log checkpoints)."""
    for name in table.column_names:
        arr = table.column(name).combine_chunks()
        stack = [(name, arr)]
        while stack:
            n, a = stack.pop()
            if pa.types.is_struct(a.type):
                stack += [
                    (f"{n}.{a.type.field(i).name}", a.field(i)) for i in range(a.type.num_fields)
                ]
            elif pa.types.is_map(a.type) or pa.types.is_list(a.type):
                stack.append((n, a.flatten()))
            else:
                yield n, a


def test_reasons_in_the_lake_keep_no_text_of_the_upload(tmp_path, ws):
    """A name that is not UTF-8 (its escaped form too), a header naming an e-mail and a
    handle, a line of raw bytes: the lake's reasons hold placeholders, 300 characters at
    most; the quarantine's reason.json keeps the whole reason."""
    import os
    import shutil

    src = simulate(tmp_path / "sim", "canonical", drivers=1, hours=0.06, seed=5)
    trip = next(p for p in src.iterdir() if p.is_dir())
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    (inbox / os.fsdecode(b"kweber\xff_gnss_log_2026.txt")).write_text("hello\n")
    header = shutil.copytree(trip, inbox / "header")
    acc = (header / "accelerometer.csv").read_text().splitlines(keepends=True)
    (header / "accelerometer.csv").write_text(
        "t_ns,kweber@example.org,handle-of-the-driver,z\n" + "".join(acc[1:])
    )
    raw = shutil.copytree(trip, inbox / "raw-bytes")
    meta = json.loads((raw / "metadata.json").read_text())
    meta["format_version"] = "kweber " + bytes(range(128, 256)).decode("latin-1") * 40
    (raw / "metadata.json").write_text(json.dumps(meta))
    results = {r.path.name: r for r in ws.ingest(inbox)}
    assert {r.status for r in results.values()} == {"quarantined"}, results
    reasons = [r for (r,) in ws.sql("SELECT reason FROM uploads")]
    reasons += [r for (r,) in ws.sql("SELECT reason FROM quarantine")]
    assert len(reasons) == 6
    codes = {r.reason_code for r in results.values()}
    assert codes == {"bad_upload_name", "missing_field", "unsupported_version"}
    for reason in reasons:
        assert len(reason) <= 300, reason
        for needle in ("kweber", "handle-of-the-driver", "@", "\\xff", "\\udcff"):
            assert needle not in reason, (needle, reason)
    kept = json.loads(next(ws.quarantine.rglob("reason.json")).read_text())
    assert kept["reason"]  # the operator's copy, outside the lake, in full


@pytest.mark.parametrize(
    ("reason", "name", "expected"),
    [
        (
            "field format_version is 'kweber', expected 1",
            "trip.zip",
            "field format_version is '<text>', expected 1",
        ),
        ("header has no 'Version: v1 kweber' line", "t.txt", "header has no '<text>' line"),
        ("invalid value 'O'Neil' in row", "t.txt", "invalid value '<text>"),
        ("the upload's name is not UTF-8", "trip.zip", "the upload's name is not UTF-8"),
        ("kweber's drive: kweber's name", "kweber", "<upload>'s drive: <upload>'s name"),
        (
            "x.zip: the upload is empty (0 bytes)",
            "x.zip",
            "<upload>: the upload is empty (0 bytes)",
        ),
        ("columns ['x', 'y'] missing", "x", "columns ['x', 'y'] missing"),
        (
            "kweber_trip.zip: entry 'kweber/gnss.csv' is a FIFO",
            "kweber_trip.zip",
            "<upload>: entry '<folder>/gnss.csv' is a FIFO",
        ),
    ],
)
def test_lake_reason_keeps_the_reason_and_drops_the_upload_text(reason, name, expected):
    from pathlib import Path

    from pipeline.ingest import lake_reason

    assert lake_reason(reason, Path(name)) == expected
