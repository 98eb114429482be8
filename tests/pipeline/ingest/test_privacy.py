"""No raw identifier, device model or coordinate reaches the lake."""

import json

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv
import pyarrow.parquet as pq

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
