"""Reader versions: the lake records which version of a format's reader read each upload,
and names the uploads an older reader read (pipeline.formats.stale_readers)."""

from __future__ import annotations

from pathlib import Path

from pipeline.formats import ADAPTERS, READER_VERSIONS, stale_readers
from pipeline.ingest import stale_uploads
from pipeline.lake import Lake


def as_read_before_versions(lake: Path | Lake) -> None:
    """Make a lake look as one from before reader versions were recorded (its manifests
    migrated from the old layout, pipeline.lake_migrate): ``reader_version`` NULL."""
    import pyarrow as pa

    lake = lake if isinstance(lake, Lake) else Lake(lake)
    lake.rewrite(
        "uploads",
        lambda files: files,
        lambda t: t.set_column(
            t.schema.get_field_index("reader_version"),
            "reader_version",
            pa.nulls(t.num_rows, pa.int32()),
        ),
    )


def test_every_reader_version_after_the_first_says_what_changed():
    for adapter in ADAPTERS:
        assert isinstance(adapter.READER_VERSION, int) and adapter.READER_VERSION >= 1
        assert set(adapter.READER_CHANGES) == set(range(2, adapter.READER_VERSION + 1)), (
            f"{adapter.NAME}: bump READER_VERSION with a READER_CHANGES line"
        )
    assert READER_VERSIONS["kitti"] == 2  # the body frame (2026-12-15)


def test_stale_readers_compares_with_the_current_versions():
    rows = [
        ("kitti", None, 2),
        ("kitti", 1, 1),  # NULL and 1 are one version: one line
        ("kitti", 2, 4),
        ("sensorlogger", 1, 2),
        (None, None, 1),
    ]
    (stale,) = stale_readers(rows)
    assert (stale.source_format, stale.read_with, stale.current, stale.uploads) == (
        "kitti",
        1,
        2,
        3,
    )
    assert "level frame" in stale.changes[0] and "rebuild" in stale.message()


def test_manifest_records_the_reader_and_an_old_lake_is_named(kitti_drives, ws):
    results = ws.ingest(*kitti_drives)
    n = sum(r.status == "ingested" for r in results)
    assert n >= 1
    rows = ws.sql(
        "SELECT source_format, reader_version, count(*) FROM uploads "
        "WHERE status = 'ingested' GROUP BY ALL"
    )
    assert rows == [("kitti", 2, n)]
    assert stale_uploads(ws.lake) == []

    as_read_before_versions(ws.lake)
    (stale,) = stale_uploads(ws.lake)
    assert (stale.source_format, stale.read_with, stale.current, stale.uploads) == (
        "kitti",
        1,
        2,
        n,
    )
    # an upload is never read twice: the same drive again is a duplicate, still stale
    ingested = next(r.path for r in results if r.status == "ingested")
    assert [r.status for r in ws.ingest(ingested)] == ["duplicate"]
    assert len(stale_uploads(ws.lake)) == 1


def test_quarantined_uploads_carry_no_reader_version(ws, tmp_path):
    bad = tmp_path / "broken.txt"
    bad.write_text("hello\n")
    (r,) = ws.ingest(bad)
    assert r.status == "quarantined"
    assert ws.sql("SELECT reader_version FROM uploads") == [(None,)]
    assert stale_uploads(ws.lake) == []
