"""Every kind of broken upload gets its reason, nothing crashes, nothing partial lands."""

import hashlib
import io
import json
import shutil
import zipfile

import numpy as np
import pytest

from tests.pipeline.ingest.conftest import simulate


def _tree_digest(p):
    if p.is_file():
        return hashlib.sha256(p.read_bytes()).hexdigest()
    return {
        str(f.relative_to(p)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(p.rglob("*"))
        if f.is_file()
    }


def _csv_rewrite(path, fn):
    lines = path.read_text().splitlines(keepends=True)
    path.write_text("".join(fn(lines[:1], lines[1:])))


@pytest.fixture(scope="module")
def canonical_upload(tmp_path_factory):
    out = simulate(tmp_path_factory.mktemp("good"), "canonical", drivers=1, hours=0.06, seed=7)
    return next(p for p in out.iterdir() if p.is_dir())


def _variant(src, inbox, name, edit=None):
    dst = inbox / name
    shutil.copytree(src, dst)
    if edit:
        edit(dst)
    return dst


def _build_bad_inbox(src, inbox):
    inbox.mkdir()
    expect = {}
    (inbox / "empty.txt").write_bytes(b"")
    expect["empty.txt"] = "empty"
    (inbox / "garbage.bin").write_bytes(np.random.default_rng(0).bytes(50_000))
    expect["garbage.bin"] = "unknown_format"
    (inbox / "not-a-zip.zip").write_text("this is text, not an archive\n")
    expect["not-a-zip.zip"] = "unknown_format"

    def truncate(d):
        data = (d / "accelerometer.csv").read_bytes()
        (d / "accelerometer.csv").write_bytes(data[: len(data) // 2 + 7])

    _variant(src, inbox, "truncated", truncate)
    expect["truncated"] = "truncated"

    def in_g(d):
        _csv_rewrite(
            d / "accelerometer.csv",
            lambda h, rows: (
                h
                + [
                    ",".join(
                        [r.split(",")[0]]
                        + [f"{float(v) / 9.80665:.6f}" for v in r.strip().split(",")[1:]]
                    )
                    + "\n"
                    for r in rows
                ]
            ),
        )

    _variant(src, inbox, "units-in-g", in_g)
    expect["units-in-g"] = "implausible_units"

    def nan_run(d):
        _csv_rewrite(
            d / "gyroscope.csv",
            lambda h, rows: (
                h
                + [
                    (r.split(",")[0] + ",nan,nan,nan\n" if 0.30 <= i / len(rows) < 0.35 else r)
                    for i, r in enumerate(rows)
                ]
            ),
        )  # a 5 % run: a dead sensor, not a glitch

    _variant(src, inbox, "nan-run", nan_run)
    expect["nan-run"] = "non_finite"

    _variant(src, inbox, "no-gnss", lambda d: (d / "gnss.csv").unlink())
    expect["no-gnss"] = "missing_stream"

    def huge_line(d):
        with open(d / "accelerometer.csv", "a") as fh:
            fh.write("1," + "9" * (20 << 20) + ",1,1\n")

    _variant(src, inbox, "huge-line", huge_line)
    expect["huge-line"] = "parse_error"

    def meta(edit):
        def apply(d):
            m = json.loads((d / "metadata.json").read_text())
            edit(m)
            (d / "metadata.json").write_text(json.dumps(m))

        return apply

    for name, edit, code in (
        ("meta-recording-string", lambda m: m.update(recording="soon"), "parse_error"),
        ("meta-device-array", lambda m: m.update(device=[1, 2]), "parse_error"),
        ("meta-driver-id-object", lambda m: m["driver"].update(id={"a": 1}), "parse_error"),
        ("meta-start-text", lambda m: m["recording"].update(start_utc_ms="x"), "parse_error"),
        # year 31 million: no clock, and no day partition to put it in
        ("meta-start-year-31m", lambda m: m["recording"].update(start_utc_ms=10**18),
         "implausible_time"),
    ):  # fmt: skip
        _variant(src, inbox, name, meta(edit))
        expect[name] = code

    def reverse(d):
        _csv_rewrite(d / "accelerometer.csv", lambda h, rows: h + rows[::-1])

    _variant(src, inbox, "time-reversed", reverse)
    expect["time-reversed"] = "unordered_time"

    def conflicting(d):  # every timestamp twice, the second with other values
        def edit(h, rows):
            out = []
            for r in rows:
                t, *v = r.strip().split(",")
                out += [r, ",".join([t, *(f"{float(x) + 0.5:.6f}" for x in v)]) + "\n"]
            return h + out

        _csv_rewrite(d / "gyroscope.csv", edit)

    _variant(src, inbox, "conflicting-duplicates", conflicting)
    expect["conflicting-duplicates"] = "conflicting_samples"

    for name, factor in (("speed-in-kmh", 3.6), ("speed-in-mph", 2.23694)):

        def scaled(d, factor=factor):
            def edit(h, rows):
                col = h[0].strip().split(",").index("speed_mps")
                out = []
                for r in rows:
                    f = r.rstrip("\n").split(",")
                    f[col] = f"{float(f[col]) * factor:.4f}" if f[col] else f[col]
                    out.append(",".join(f) + "\n")
                return h + out

            _csv_rewrite(d / "gnss.csv", edit)

        _variant(src, inbox, name, scaled)
        expect[name] = "implausible_speed"

    def cut_at_line(d):  # 70 % of the accelerometer's rows, every line whole
        _csv_rewrite(d / "accelerometer.csv", lambda h, rows: h + rows[: int(len(rows) * 0.7)])

    _variant(src, inbox, "accelerometer-cut-at-a-line", cut_at_line)
    expect["accelerometer-cut-at-a-line"] = "truncated"

    def in_ms(d):  # every clock in milliseconds where nanoseconds are expected
        for f in ("accelerometer.csv", "gyroscope.csv", "magnetometer.csv", "gnss.csv"):

            def edit(h, rows):
                return h + [
                    str(int(r.split(",", 1)[0]) // 1_000_000) + "," + r.split(",", 1)[1]
                    for r in rows
                ]

            _csv_rewrite(d / f, edit)

    _variant(src, inbox, "timestamps-in-ms", in_ms)
    expect["timestamps-in-ms"] = "timestamp_unit"

    def clock_jump(d):  # from 60 % on, the GNSS clock reads 120 s earlier
        def edit(h, rows):
            cut = int(len(rows) * 0.6)
            jumped = [
                str(int(r.split(",", 1)[0]) - 120 * 10**9) + "," + r.split(",", 1)[1]
                for r in rows[cut:]
            ]
            return h + rows[:cut] + jumped

        _csv_rewrite(d / "gnss.csv", edit)

    _variant(src, inbox, "gnss-clock-jumps-back", clock_jump)
    expect["gnss-clock-jumps-back"] = "clock_jump"

    def symlinked(d):
        outside = d.parent.parent / f"{d.name}-gyroscope.csv"  # not in the inbox
        (d / "gyroscope.csv").rename(outside)
        (d / "gyroscope.csv").symlink_to(outside)

    _variant(src, inbox, "symlinked-member", symlinked)
    expect["symlinked-member"] = "symlink_member"

    def row_not_utf8(d):  # a row of bytes that are not UTF-8 (Arrow cannot even quote it)
        data = (d / "accelerometer.csv").read_bytes()
        cut = data.index(b"\n", 5000) + 1
        (d / "accelerometer.csv").write_bytes(data[:cut] + b"\xff\xfe,1,2\n" + data[cut:])

    _variant(src, inbox, "row-not-utf8", row_not_utf8)
    expect["row-not-utf8"] = "parse_error"

    def header_not_utf8(d):
        data = (d / "gnss.csv").read_bytes()
        (d / "gnss.csv").write_bytes(b"t_ns,\xff\xfe" + data[data.index(b",") + 1 :])

    _variant(src, inbox, "header-not-utf8", header_not_utf8)
    expect["header-not-utf8"] = "not_text"

    whole = io.BytesIO()
    with zipfile.ZipFile(whole, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for f in sorted(src.iterdir()):
            zf.write(f, f"trip/{f.name}")
    data = whole.getvalue()
    (inbox / "cut-short.zip").write_bytes(data[: len(data) * 6 // 10])
    expect["cut-short.zip"] = "truncated_archive"

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf, pytest.warns(UserWarning, match="Duplicate name"):
        for f in sorted(src.iterdir()):
            zf.write(f, f"trip/{f.name}")
        zf.writestr("trip/accelerometer.csv", b"t_ns,x,y,z\n")
    (inbox / "duplicate-member.zip").write_bytes(buf.getvalue())
    expect["duplicate-member.zip"] = "duplicate_member"

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        zf.writestr("trip/metadata.json", (src / "metadata.json").read_bytes())
        zf.writestr("../../etc/evil.csv", b"t_ns,x,y,z\n")
    (inbox / "traversal.zip").write_bytes(buf.getvalue())
    expect["traversal.zip"] = "unsafe_archive"

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("trip/metadata.json", (src / "metadata.json").read_bytes())
        zf.writestr("trip/accelerometer.csv", b"\0" * (64 << 20))
    (inbox / "bomb.zip").write_bytes(buf.getvalue())
    expect["bomb.zip"] = "zip_bomb"
    return expect


def test_bad_inputs_are_quarantined_with_their_reasons(canonical_upload, tmp_path, ws, monkeypatch):
    import sys

    inbox = tmp_path / "inbox"
    expect = _build_bad_inbox(canonical_upload, inbox)
    originals = {name: _tree_digest(inbox / name) for name in expect}
    unraisable = []  # what Python would print as "Exception ignored in: ..."
    monkeypatch.setattr(sys, "unraisablehook", unraisable.append)
    results = {r.path.name: r for r in ws.ingest(inbox)}
    monkeypatch.undo()
    assert not unraisable, [(u.object, u.exc_value) for u in unraisable]
    assert set(results) == set(expect)
    for name, code in expect.items():
        r = results[name]
        assert (r.status, r.reason_code) == ("quarantined", code), (name, r.reason)
        assert r.reason and "\n" not in r.reason
        kept = ws.quarantine / r.upload_hash / "original" / name
        assert _tree_digest(kept) == originals[name], name  # every original kept, byte for byte
    # none left partial rows: the lake holds quarantine rows only
    assert ws.sql("SELECT count(*) FROM trajectories") == [(0,)]
    assert ws.sql("SELECT count(*) FROM imu") == [(0,)]
    assert ws.sql("SELECT count(*) FROM quarantine") == [(len(expect),)]
    reasons = dict(ws.sql("SELECT reason_code, count(*) FROM uploads GROUP BY 1"))
    assert sum(reasons.values()) == len(expect)
    assert not list((tmp_path / "etc").glob("*")) if (tmp_path / "etc").exists() else True


def test_shuffled_duplicated_and_single_bad_rows_are_repaired_and_counted(
    canonical_upload, tmp_path, ws
):
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    rng = np.random.default_rng(1)

    def shuffle_and_duplicate(d):
        def edit(h, rows):
            rows = rows + rows[100:150]  # 50 exact duplicates
            order = rng.permutation(len(rows))
            return h + [rows[i] for i in order]

        _csv_rewrite(d / "accelerometer.csv", edit)

    def one_bad_row(d):
        _csv_rewrite(
            d / "gyroscope.csv",
            lambda h, rows: h + rows[:500] + ["1234,0.1,abc,0.3\n", "9,9\n"] + rows[500:],
        )

    from tests.pipeline.ingest.conftest import Workspace

    _variant(canonical_upload, inbox, "shuffled", shuffle_and_duplicate)
    _variant(canonical_upload, inbox, "bad-rows", one_bad_row)
    _variant(canonical_upload, inbox, "clean")
    # each repaired copy on its own lake: the repair gives the clean recording's seconds
    lakes = {n: Workspace(tmp_path / n) for n in ("shuffled", "bad-rows", "clean")}
    res = {n: w.ingest(inbox / n)[0] for n, w in lakes.items()}
    assert {r.status for r in res.values()} == {"ingested"}, {k: r.reason for k, r in res.items()}
    d = res["shuffled"].dropped
    assert d["accelerometer: duplicate timestamp"] == 50
    assert d["accelerometer: out-of-order timestamps sorted"] > 1000
    assert res["bad-rows"].dropped["gyroscope.csv: malformed row"] == 2
    assert res["shuffled"].n_seconds == res["clean"].n_seconds == res["bad-rows"].n_seconds
    # and on one lake they are one recording: the repaired copies are duplicates
    together = {r.path.name: r.status for r in ws.ingest(inbox)}
    assert sorted(together.values()) == ["duplicate", "duplicate", "ingested"]
    dropped = {n: w.sql("SELECT n_dropped FROM uploads")[0][0] for n, w in lakes.items()}
    assert dropped["clean"] == 0 and dropped["bad-rows"] == 2 and dropped["shuffled"] >= 52


def test_hidden_names_are_accounted_for_never_silently_skipped(canonical_upload, tmp_path, ws):
    """Every entry of a scanned folder is in the summary: a dot name is still being written
    (waiting, the inbox's convention), OS metadata is skipped; renamed, it is ingested."""
    inbox = tmp_path / "inbox"
    inbox.mkdir()
    archive = inbox / "....zip"
    with zipfile.ZipFile(archive, "w") as zf:
        for f in sorted(canonical_upload.iterdir()):
            zf.write(f, f"trip/{f.name}")
    (inbox / "..kweber_gnss_log_2026_03_14.txt").write_text("GnssLogger copy in progress\n")
    (inbox / ".DS_Store").write_bytes(b"\0\0\0\1Bud1")
    (inbox / "._trip.zip").write_bytes(b"\0\5\26\7")
    _variant(canonical_upload, inbox, "visible")
    results = {r.path.name: r for r in ws.ingest(inbox)}
    assert set(results) == {p.name for p in inbox.iterdir()}  # all five accounted for
    got = {n: (r.status, r.reason_code) for n, r in results.items()}
    assert got == {
        "....zip": ("waiting", "hidden_name"),
        "..kweber_gnss_log_2026_03_14.txt": ("waiting", "hidden_name"),
        ".DS_Store": ("skipped", None),
        "._trip.zip": ("skipped", None),
        "visible": ("ingested", None),
    }
    assert ws.sql("SELECT count(*) FROM uploads") == [(1,)]  # nothing else committed
    archive.rename(inbox / "trip.zip")
    again = {r.path.name: r.status for r in ws.ingest(inbox / "trip.zip")}
    assert again == {"trip.zip": "duplicate"}  # the same recording as "visible"


def test_a_linked_inbox_is_read_as_the_folder_it_names(canonical_upload, tmp_path, ws):
    from pipeline.ingest import discover

    real = tmp_path / "real-inbox"
    real.mkdir()
    _variant(canonical_upload, real, "trip")
    (tmp_path / "inbox").symlink_to(real)
    assert [p.name for p in discover([tmp_path / "inbox"])] == ["trip"]
