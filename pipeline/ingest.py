"""Ingestion: uploads in, lake rows or quarantine out, exactly once per upload content.

``ingest_path`` handles one upload end to end: hash its bytes (its identity), skip it if
the lake already committed that hash, else detect the format, parse, validate, cut out
the privacy zones, segment, pseudonymise and commit; anything that cannot land is copied
byte for byte to the quarantine (pipeline.quarantine) with its reason, and committed as
quarantined. Nothing an upload contains can crash a run: unexpected errors quarantine it
too. ``ingest_uploads`` prepares uploads one by one and commits them in batches, one Delta
commit per table per batch (pipeline.lake: exactly once, whoever else writes).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import hashlib
import json
import os
import re
import traceback
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline import quarantine, tracks
from pipeline.anonymize import device_class, key_fingerprint, pseudonym
from pipeline.errors import DvseError, Rejected, printable
from pipeline.files import file_kind, hash_file, tree_size
from pipeline.formats import ADAPTERS, READER_VERSIONS, StaleReader, detect, stale_readers
from pipeline.formats.source import Upload, is_side_file, side_file, stem
from pipeline.lake import (
    SCHEMA_VERSION,
    SCHEMAS,
    Lake,
    UploadRows,
    arrow_table,
    duplicate_reason,
    numpy_dtype,
)
from pipeline.queries import sql_text
from pipeline.recording import Recording, Stream
from pipeline.segment import SegmentConfig, bins, labels, segment
from pipeline.storage import Store
from pipeline.validate import Limits, validate


@dataclass(frozen=True)
class Provenance:
    """What the person ingesting a batch says about its uploads (``dvse ingest`` flags)."""

    evaluation_only: bool = False  # no split ever puts these trajectories in train or val
    training_only: bool = False  # every split puts these in train (real labelled drives)
    published: bool = False  # a published data set: no privacy zones (they eat short drives)
    # the pseudonyms of the driver and device that sent it, where the sender is known (the
    # upload service's device token): they replace whatever ids the files carry
    driver_pseudonym: str | None = None
    device_pseudonym: str | None = None

    def __post_init__(self) -> None:
        if self.evaluation_only and self.training_only:
            raise ValueError("an upload is evaluation-only or training-only, not both")


@dataclass
class IngestResult:
    path: Path
    upload_hash: str
    # ingested | duplicate | quarantined | waiting (still being written) | failed |
    # skipped (operating-system metadata: never an upload)
    status: str
    source_format: str | None = None
    n_trajectories: int = 0
    n_seconds: int = 0
    reason_code: str | None = None
    reason: str | None = None
    dropped: Counter = field(default_factory=Counter)


def upload_hash(path: Path) -> str:
    """SHA-256 identity of an upload's bytes, readable or not."""
    try:
        up = Upload.open(path)
    except Rejected:
        return _raw_hash(path)
    try:
        return up.content_hash()
    finally:
        up.close()


def content_id(rec: Recording) -> str:
    """The recording's identity apart from its bytes: device, start and every cleaned
    sample and fix. Two copies of one recording (CRLF line ends, a trailing newline, a
    ``.DS_Store``, zipped again) parse to the same samples and so the same id."""
    h = hashlib.sha256(b"dvse content v1\0")
    h.update(f"{rec.device_id}\0{rec.start_utc_ms}\0".encode())
    for s in (rec.acc, rec.gyro):
        h.update(np.ascontiguousarray(s.t_ns).tobytes())
        h.update(np.ascontiguousarray(s.xyz, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(rec.gnss.t_ns).tobytes())
    h.update(np.ascontiguousarray(rec.gnss.speed).tobytes())
    return h.hexdigest()


def _snapshot(path: Path) -> tuple:
    """(name, size, mtime) of every entry of an upload, links not followed: what changes
    while an app or a copy is still writing it."""
    if file_kind(path) != "dir":
        with contextlib.suppress(OSError):
            st = path.lstat()
            return ((path.name, st.st_size, st.st_mtime_ns),)
        return ()
    out = []
    for root, _, files in os.walk(path, followlinks=False):
        for f in sorted(files):
            with contextlib.suppress(OSError):
                st = Path(root, f).lstat()
                out.append((os.path.join(root, f), st.st_size, st.st_mtime_ns))
    return tuple(sorted(out))


def _raw_hash(path: Path) -> str:
    """The identity of an upload that cannot be opened: its regular files' bytes and
    every entry's name and kind (links by their target, nothing else read); a 0-byte file
    or a link by its name too, so that two of them are not one duplicate."""
    h = hashlib.sha256()
    kind = file_kind(path)
    h.update(kind.encode() + b"\0")
    if kind == "file":
        hash_file(h, path)
        if path.stat().st_size == 0:
            h.update(os.fsencode(path.name))
    elif kind == "symlink":
        h.update(os.fsencode(path.name) + b"\0" + os.fsencode(os.readlink(path)))
    elif kind == "dir":
        h.update(os.fsencode(path.name) + b"\0")
        for root, dirs, files in sorted(os.walk(path, followlinks=False)):
            for entry in sorted([*dirs, *files]):
                p = Path(root) / entry
                k = file_kind(p)
                h.update(os.fsencode(p.relative_to(path)) + b"\0" + k.encode() + b"\0")
                if k == "file":
                    hash_file(h, p)
    else:
        h.update(os.fsencode(path.name))
    return h.hexdigest()


# what operating systems leave in folders: never an upload, reported as skipped
OS_METADATA = (".DS_Store", ".Spotlight-V100", ".Trashes", ".fseventsd", "Thumbs.db")


def discover(paths: Iterable[Path]) -> list[Path]:
    """Uploads named by ``paths``: an upload itself, or a folder of uploads (an inbox).
    Every entry is listed, hidden ones too (:func:`prepare` reports them): the summary
    accounts for everything it was given; only side files go with their upload."""
    found: list[Path] = []
    for p in paths:
        if not p.exists() and not p.is_symlink():
            raise FileNotFoundError(f"{p}: no such file or folder")
        if p.is_dir() and not _is_upload_dir(p):  # a folder named here is followed if linked
            found += sorted(c for c in p.iterdir() if not is_side_file(c))
        else:
            found.append(p)
    return found


def hidden(path: Path) -> IngestResult | None:
    """An entry a scan does not read: operating-system metadata (``skipped``), or a name
    starting with ``.``, which by the inbox's convention is still being written
    (``waiting``: an uploader renames it into place when it is whole)."""
    name = path.name
    if name in OS_METADATA or name.startswith("._"):
        return IngestResult(path, "", "skipped", reason="operating-system metadata, not an upload")
    if name.startswith("."):
        return IngestResult(
            path,
            "",
            "waiting",
            reason_code="hidden_name",
            reason="a name starting with '.' is still being written (the inbox's convention); "
            "rename it without the dot to ingest it",
        )
    return None


def _is_upload_dir(p: Path) -> bool:
    try:
        up = Upload.open(p)
    except Rejected:
        return False
    return any(a.sniff(up) for a in ADAPTERS if a.NAME != "gnsslogger")


def _day(rec: Recording) -> str:
    if rec.start_utc_ms is None:
        return "unknown"
    return dt.datetime.fromtimestamp(rec.start_utc_ms / 1000, tz=dt.UTC).strftime("%Y-%m-%d")


def _flags(evaluation_only: bool, training_only: bool) -> str:
    if evaluation_only:
        return "--evaluation-only"
    return "--training-only" if training_only else "neither --evaluation-only nor --training-only"


def _flags_differ(lake: Lake, h: str, provenance: Provenance) -> str | None:
    """Why a re-ingest of upload ``h`` with a flag it was not stored with changes
    nothing, ``None`` where they agree: an upload is never ingested twice, so the flags
    it landed with stay (not a silent duplicate). Only a re-ingest that gives a flag reads
    the stored ones: a plain rerun over the inbox (the common duplicate) reads no data."""
    import pyarrow.compute as pc

    if not (provenance.evaluation_only or provenance.training_only):
        return None

    rows = lake.read(
        "trajectories", pc.field("upload_hash") == h, ["evaluation_only", "training_only"]
    )
    if rows.num_rows == 0:
        return None
    stored = (bool(rows.column(0)[0].as_py()), bool(rows.column(1)[0].as_py()))
    if stored == (provenance.evaluation_only, provenance.training_only):
        return None
    return (
        f"ingested before with {_flags(*stored)}, now given "
        f"{_flags(provenance.evaluation_only, provenance.training_only)}: the stored flags "
        "stay (an upload is never ingested twice)"
    )


def _truth_sidecar(path: Path) -> tuple[Stream, Stream] | None:
    """The simulator's evaluation-only truth: forward speed and phone pose (vector part of
    the unit quaternion ``R_v_p`` with ``w >= 0``)."""
    sidecar = side_file(path, ".truth.parquet")
    if not sidecar.is_file():
        return None
    t = pq.read_table(sidecar, columns=["t_ns", "speed_mps", "q_w", "q_x", "q_y", "q_z"])
    t_ns = t.column("t_ns").to_numpy()
    speed = t.column("speed_mps").to_numpy().astype(np.float64)
    z = np.zeros_like(speed)
    q = np.stack([t.column(c).to_numpy().astype(np.float64) for c in ("q_x", "q_y", "q_z")], -1)
    q *= np.where(t.column("q_w").to_numpy() < 0, -1.0, 1.0)[:, None]
    return Stream(t_ns, np.stack([speed, z, z], axis=-1)), Stream(t_ns, q)


SENSORS = ("acc", "gyro", "mag")
# the columns of pipeline.segment.labels: the gnss table's, but the keys every table has
GNSS_COLUMNS = tuple(
    n for n in SCHEMAS["gnss"].names if n not in ("trajectory_id", "upload_hash", "day")
)


def _in_lake_types(table: str, columns: dict) -> dict[str, np.ndarray]:
    """One piece's columns as NumPy arrays of the lake's widths (pipeline.lake.SCHEMAS:
    ``float32`` axes and speeds), before the pieces are joined; a string column (the
    trajectory and sensor, coded later) as ``int32`` codes."""
    out = {}
    for k, v in columns.items():
        kind = "int32" if k in ("trajectory_id", "sensor") else numpy_dtype(table, k)
        out[k] = np.asarray(v, dtype=kind)
    return out


def _coded(codes: np.ndarray, values: list[str]) -> pa.DictionaryArray:
    """A repetitive string column as codes into its few values (written as such to Parquet)."""
    return pa.DictionaryArray.from_arrays(
        pa.array(codes, pa.int32()), pa.array(values, pa.string())
    )


def _tables(
    rec: Recording,
    h: str,
    day: str,
    secret: bytes,
    cfg: SegmentConfig,
    provenance: Provenance,
    pieces: list | None = None,
) -> tuple[dict[str, pa.Table], list]:
    """The upload's rows of the ``trajectories``, ``imu`` and ``gnss`` tables (types and
    column order from ``pipeline.lake.SCHEMAS``); ``pieces``: its trajectories, where
    they are segmented already."""
    pieces = segment(rec, cfg) if pieces is None else pieces
    rate = rec.acc.rate_hz()
    driver = provenance.driver_pseudonym or pseudonym(secret, "driver", rec.driver_id)
    device = provenance.device_pseudonym or pseudonym(secret, "device", rec.device_id)
    traj: list[dict] = []
    imu_parts, gnss_parts, tids = [], [], []
    for pos, piece in enumerate(pieces):
        tid = hashlib.sha256(f"{h}:{piece.index}".encode()).hexdigest()[:20]
        tids.append(tid)
        lab = labels(rec, piece)
        traj.append(
            {
                "trajectory_id": tid,
                "upload_hash": h,
                "day": day,
                "segment_index": piece.index,
                "driver_pseudonym": driver,
                "device_pseudonym": device,
                "device_class": device_class(rec.frame, rate),
                "source_format": rec.source_format,
                "frame": rec.frame,
                "imu_rate_hz": rate,
                "n_seconds": piece.n_seconds,
                "n_labeled": int(lab["labeled"].sum()),
                "has_truth": bool(np.isfinite(lab["truth_speed_mps"]).any()),
                "simulated": rec.simulated,
                "cut_before": piece.cut_before,
                "cut_after": piece.cut_after,
                "evaluation_only": provenance.evaluation_only,
                "training_only": provenance.training_only,
            }
        )
        for sensor, stream in rec.streams().items():
            idx, rel, sec = bins(stream, piece)
            xyz = stream.xyz[idx]
            imu_parts.append(
                _in_lake_types(
                    "imu",
                    {
                        "trajectory_id": np.full(idx.size, pos),
                        "sensor": np.full(idx.size, SENSORS.index(sensor)),
                        "t_ns": rel,
                        "sec": sec,
                        **{axis: xyz[:, i] for i, axis in enumerate("xyz")},
                    },
                )
            )
        lab = {k: lab[k] for k in GNSS_COLUMNS}
        gnss_parts.append(
            _in_lake_types("gnss", {"trajectory_id": np.full(piece.n_seconds, pos), **lab})
        )

    def concat(table: str, parts: list[dict]) -> pa.Table:
        keys = list(parts[0]) if parts else ["trajectory_id"]
        out = {  # each column's parts freed as it is joined: one copy of the table
            k: np.concatenate([p.pop(k) for p in parts]) if parts else np.zeros(0, np.int32)
            for k in keys
        }
        n = len(out["trajectory_id"])
        out["trajectory_id"] = _coded(out["trajectory_id"], tids)
        if "sensor" in out:
            out["sensor"] = _coded(out["sensor"], list(SENSORS))
        out["upload_hash"] = _coded(np.zeros(n, dtype=np.int32), [h])
        out["day"] = pa.repeat(pa.scalar(day), n)  # the partition: a plain string
        return arrow_table(table, out)

    imu = concat("imu", imu_parts)
    gnss = concat("gnss", gnss_parts)
    trajectories = arrow_table(
        "trajectories", {k: [t[k] for t in traj] for k in (traj[0] if traj else ())}
    )
    return {"trajectories": trajectories, "imu": imu, "gnss": gnss}, pieces


def _manifest(
    h: str,
    day: str,
    status: str,
    fmt: str | None,
    rec: Recording | None,
    n_traj: int,
    n_sec: int,
    dropped: Counter,
    code=None,
    reason=None,
    content: str | None = None,
) -> dict:
    return {
        "upload_hash": h,
        "day": day,
        "status": status,
        "source_format": fmt,
        "n_acc": len(rec.acc) if rec else 0,
        "n_gyro": len(rec.gyro) if rec else 0,
        "n_mag": len(rec.mag) if rec and rec.mag is not None else 0,
        "n_fixes": len(rec.gnss) if rec else 0,
        "n_trajectories": n_traj,
        "n_seconds": n_sec,
        "n_dropped": int(sum(dropped.values())),
        "dropped": json.dumps(dict(sorted(dropped.items()))),
        "reason_code": code,
        "reason": reason,
        "schema_version": SCHEMA_VERSION,
        "content_id": content,
        "reader_version": READER_VERSIONS.get(fmt) if rec is not None else None,
    }


MAX_REASON = 300  # characters of a reason in the lake (the quarantine's reason.json: all)
# a quote opens after no letter (the upload's name: an apostrophe) and closes before none;
# one left open (a message cut short, a quote inside the value) runs to the end
_QUOTED = re.compile(
    r"(?<![\w>])'([^'\n]*)'(?!\w)"
    r"|(?<![\w>])\"([^\"\n]*)\"(?!\w)"
    r"|(?<![\w>])(['\"])[^\n]*$"
)
MIN_NAME = 4  # shorter upload names are replaced as quoted text only (not in prose)
_EMAIL = re.compile(r"[\w.+-]+@[\w-]+(?:\.[\w-]+)+")
_BYTES = re.compile(  # escaped bytes (\xff, \udcff, \377) and long runs of hex digits
    r"(?:\\(?:x[0-9a-fA-F]{2}|u[0-9a-fA-F]{4}|U[0-9a-fA-F]{8}|[0-7]{3}))+|[0-9a-fA-F]{16,}"
)
_LONG = re.compile(r"[^\s,;:()\[\]<>'\"]{41,}")  # a token longer than any spec name


def lake_reason(reason: str, path: Path) -> str:
    """The reason as the lake keeps it: a closed vocabulary. The upload's own name (in
    any spelling: it may carry a handle) becomes ``<upload>``; a quoted name the formats'
    specs do not define (a member, a header, a value), an e-mail address, escaped or
    hexadecimal bytes and any overlong token become placeholders; numbers that look like
    content were redacted already (pipeline.errors.redact); at most ``MAX_REASON``
    characters. The quarantine's ``reason.json`` keeps the whole reason."""
    from pipeline.formats import SPEC_NAMES

    names = {path.name, stem(path)}
    names |= {ascii(n)[1:-1] for n in names} | {repr(n)[1:-1] for n in names}
    for name in sorted(names, key=len, reverse=True):
        if len(name) >= MIN_NAME:  # whole words only: "upload" is also a word of prose
            reason = re.sub(rf"(?<![\w.]){re.escape(name)}(?![\w])", "<upload>", reason)

    def quoted(m: re.Match) -> str:
        if m.group(3) is not None:
            return "'<text>"
        inner = m.group(1) if m.group(1) is not None else m.group(2)
        base = inner.rsplit("/", 1)[-1]
        if inner in SPEC_NAMES or inner == "<upload>":
            return m.group(0)
        if base in SPEC_NAMES:  # a known member inside a folder of the upload's naming
            return f"'<folder>/{base}'"
        return "'<text>'"

    reason = _QUOTED.sub(quoted, reason)
    reason = _EMAIL.sub("<email>", reason)
    reason = _BYTES.sub("<bytes>", reason)
    reason = _LONG.sub("<text>", reason)
    reason = printable(reason)
    if len(reason) > MAX_REASON:
        reason = reason[: MAX_REASON - 1].rsplit(" ", 1)[0] + "…"
    return reason


def _quarantined(
    path: Path, h: str, store: Store, code: str, reason: str, fmt: str | None
) -> UploadRows:
    """Keep the original bytes (pipeline.quarantine), and the rows that record it."""
    quarantine.keep(store, path, h, code, reason, fmt)
    kind = {"dir": "dir", "symlink": "symlink"}.get(file_kind(path), "file")
    reason = lake_reason(reason, path)
    row = {
        "upload_hash": h,
        "day": "unknown",
        "reason_code": code,
        "reason": reason,
        "original_kind": kind,
        "original_bytes": tree_size(path),
    }
    manifest = _manifest(h, "unknown", "quarantined", fmt, None, 0, 0, Counter(), code, reason)
    return UploadRows(h, manifest, {"quarantine": arrow_table("quarantine", _row(row))})


def _row(values: dict) -> dict:
    return {k: [v] for k, v in values.items()}


@dataclass
class Pending:
    """The uploads of a batch, prepared and not yet committed: their hashes, and the
    upload holding each recording content."""

    hashes: set[str] = field(default_factory=set)
    content: dict[str, str] = field(default_factory=dict)
    tracks: dict[str, str] = field(default_factory=dict)  # track key -> upload

    def add(self, rows: UploadRows) -> None:
        self.hashes.add(rows.upload_hash)
        if rows.status == "ingested" and rows.content_id:
            self.content.setdefault(rows.content_id, rows.upload_hash)
        if rows.status == "ingested" and "tracks" in rows.tables:
            for k in rows.tables["tracks"].column("key").to_pylist():
                self.tracks.setdefault(k, rows.upload_hash)

    def clear(self) -> None:
        self.hashes.clear()
        self.content.clear()
        self.tracks.clear()


@dataclass
class Prepared:
    """An upload read and decided, not yet committed: its result, and its rows (none for
    an upload the lake holds already, or one still being written)."""

    result: IngestResult
    rows: UploadRows | None = None

    @property
    def nbytes(self) -> int:
        return sum(t.nbytes for t in self.rows.tables.values()) if self.rows else 0


def prepare(
    path: Path,
    lake: Lake,
    quarantine_store: Path | Store,
    secret: bytes,
    cfg: SegmentConfig | None = None,
    limits: Limits | None = None,
    provenance: Provenance | None = None,
    pending: Pending | None = None,
) -> Prepared:
    """Read one upload and decide it: hash, detect, parse, validate, cut the privacy
    zones, segment, pseudonymise (or quarantine it: its original bytes are kept now, its
    rows committed with the rest). ``pending``: the uploads prepared but not yet
    committed (the batch), so that a copy inside the batch is a duplicate too."""
    cfg = cfg or SegmentConfig()
    provenance = provenance or Provenance()
    store = Store.of(quarantine_store)
    pending = pending if pending is not None else Pending()
    skipped = hidden(path)
    if skipped is not None:
        return Prepared(skipped)
    before = _snapshot(path)
    try:
        h = upload_hash(path)
    except OSError as exc:  # unreadable (permissions, vanished): named by its path
        h = hashlib.sha256(b"unreadable\0" + os.fsencode(path.resolve())).hexdigest()
        reason = f"{path.name}: cannot be read ({type(exc).__name__}: {exc.strerror})"
        rows = _quarantined(path, h, store, "unreadable", reason, None)
        return Prepared(
            IngestResult(path, h, "quarantined", reason_code="unreadable", reason=reason), rows
        )
    if h in pending.hashes:
        return Prepared(IngestResult(path, h, "duplicate"))
    if lake.committed(h):
        return Prepared(
            IngestResult(path, h, "duplicate", reason=_flags_differ(lake, h, provenance))
        )
    fmt = None

    def refused(exc: Exception) -> Prepared:
        """The upload cannot land: its bytes kept, its reason recorded."""
        if isinstance(exc, Rejected):
            rows = _quarantined(path, h, store, exc.code, str(exc), fmt)
            res = IngestResult(path, h, "quarantined", fmt, reason_code=exc.code, reason=str(exc))
            return Prepared(res, rows)
        # a bug must not lose the upload or stop the run
        reason = f"internal error: {type(exc).__name__}: {exc}"
        rows = _quarantined(path, h, store, "internal_error", reason, fmt)
        detail = reason + "\n" + traceback.format_exc(limit=3)
        res = IngestResult(path, h, "quarantined", fmt, reason_code="internal_error", reason=detail)
        return Prepared(res, rows)

    try:  # what the upload holds: nothing here reads the lake
        up = Upload.open(path)
        try:
            up.refuse_oversize()
            adapter = detect(up)
            fmt = adapter.NAME
            rec = adapter.read(up)
        finally:
            up.close()
        if rec.truth_speed is None:
            truth = _truth_sidecar(path)
            if truth is not None:
                rec.truth_speed, rec.truth_pose = truth
                rec.simulated = True
        rec = validate(rec, limits)
        if provenance.published:  # after validation: only the privacy zones change
            rec.public_benchmark = True
        day = _day(rec)
        cid = content_id(rec)
        t_fix, near = tracks.fix_keys(rec, secret)
    except Exception as exc:
        return refused(exc)
    # what the lake holds of it: a storage error here raises (the run is retried), it
    # never quarantines a good upload
    owner = pending.content.get(cid) or lake.content_owner(cid)
    held = {}
    if owner is None or owner == h:
        held = lake.track_owners(_days_around(day), sorted(set(near.ravel())))
        held.update({k: u for k, u in pending.tracks.items() if u != h})
    drive_owner, adds = None, np.zeros(len(near), dtype=bool)
    try:
        pieces = None
        if owner in (None, h):
            drive_owner, adds, pieces = _same_drive(rec, t_fix, near, held, cfg, limits)
            owner = drive_owner or owner
        tables, pieces = (
            ({}, [])
            if owner not in (None, h)
            else _tables(rec, h, day, secret, cfg, provenance, pieces)
        )
    except Exception as exc:
        return refused(exc)
    # the keys of the fixes this upload adds that landed in a trajectory
    new_keys = list(dict.fromkeys(near[adds & tracks.inside(t_fix, pieces), 1]))
    if _snapshot(path) != before:  # a file still being written: the next run takes it
        return Prepared(
            IngestResult(
                path,
                h,
                "waiting",
                fmt,
                reason="it changed while it was read (still being written?); the next run takes it",
            )
        )
    if owner is not None and owner != h:  # the same recording (or drive) in other bytes
        reason = same_drive_reason(owner) if drive_owner else duplicate_reason(owner)
        manifest = _manifest(h, day, "duplicate", fmt, rec, 0, 0, Counter(), None, reason, cid)
        res = IngestResult(path, h, "duplicate", fmt, reason=reason, dropped=rec.dropped)
        return Prepared(res, UploadRows(h, manifest))
    if new_keys:
        n = len(new_keys)
        tables["tracks"] = arrow_table(
            "tracks", {"upload_hash": [h] * n, "day": [day] * n, "key": new_keys}
        )
    n_sec = sum(p.n_seconds for p in pieces)
    manifest = _manifest(h, day, "ingested", fmt, rec, len(pieces), n_sec, rec.dropped, content=cid)
    res = IngestResult(path, h, "ingested", fmt, len(pieces), n_sec, dropped=rec.dropped)
    return Prepared(res, UploadRows(h, manifest, tables))


def _days_around(day: str) -> list[str]:
    """The day and its neighbours (a drive across midnight; a clock a little off)."""
    if day == "unknown":
        return [day]
    d = dt.date.fromisoformat(day)
    return [(d + dt.timedelta(days=k)).isoformat() for k in (-1, 0, 1)]


def _same_drive(rec: Recording, t_fix, near, held: dict[str, str], cfg, limits):
    """The recording against the tracks the lake and the batch hold (``held``: key ->
    upload; pipeline.tracks), judged on the fixes of its own trajectories (past its
    privacy zones, as the lake keeps them): ``(owner, adds, pieces)``. ``owner``: the
    upload holding it, when most of those fixes are held (a duplicate), else ``None``;
    ``adds``: which fixes this upload may add, the recording cropped past a held run
    that starts or ends it (counted in ``rec.dropped``); ``pieces``: its trajectories,
    when no crop changed them (``None``: segment it again)."""
    none = np.zeros(len(near), dtype=bool)
    if not len(near):
        return None, none, None
    pieces = segment(rec, cfg)
    mine = tracks.inside(t_fix, pieces)
    if not mine.any():
        return None, mine, pieces
    ov = tracks.overlap(near[mine], held)
    if ov.duplicate:
        return ov.owner, none, pieces
    span = tracks.free_span(t_fix[mine], ov.held)
    if span is None:
        return None, ~none, pieces
    lo, hi = span
    before = len(rec.acc)
    tracks.crop(rec, lo, hi)
    seconds = (rec.acc.t_ns[-1] - rec.acc.t_ns[0]) / 1e9 if len(rec.acc) > 1 else 0.0
    if seconds < (limits or Limits()).min_duration_s or not len(rec.gnss):
        return ov.owner, none, None  # what is left is too short to be a drive of its own
    rec.dropped["accelerometer: samples of a drive another upload holds"] += before - len(rec.acc)
    return None, (t_fix >= lo) & (t_fix <= hi), None


def same_drive_reason(owner: str) -> str:
    return (
        f"the same drive as upload {owner[:12]} (its GNSS track: another app's export of "
        "it, or another cut of it)"
    )


def commit(lake: Lake, batch: list[Prepared], secret: bytes | None = None) -> list[IngestResult]:
    """Commit the rows of a batch of prepared uploads in one commit per table
    (pipeline.lake.Lake.commit_uploads); each result says how its upload ended (another
    writer may have committed the same upload, or the same recording, first)."""
    rows = [p.rows for p in batch if p.rows is not None]
    if rows and secret is not None:
        lake.check_key(key_fingerprint(secret))  # the first commit records the key
    ended = lake.commit_uploads(rows) if rows else {}
    out = []
    for p in batch:
        res = p.result
        done = ended.get(res.upload_hash) if p.rows is not None else None
        if done is not None and done.status != res.status:
            res = IngestResult(
                res.path, res.upload_hash, done.status, res.source_format, reason=done.reason
            )
        out.append(res)
    return out


def ingest_path(
    path: Path,
    lake: Lake,
    quarantine_store: Path | Store,
    secret: bytes,
    cfg: SegmentConfig | None = None,
    limits: Limits | None = None,
    provenance: Provenance | None = None,
) -> IngestResult:
    """One upload end to end, committed on its own (a batch of one)."""
    prepared = prepare(path, lake, quarantine_store, secret, cfg, limits, provenance)
    return commit(lake, [prepared], secret)[0]


def stale_uploads(lake: Lake) -> list[StaleReader]:
    """The lake's ingested uploads that an older version of their format's reader read
    (pipeline.formats): data the current reader would read differently."""
    lake.init()
    return stale_readers(lake.connect().sql(sql_text("reader_versions")).fetchall())


@dataclass(frozen=True)
class Batching:
    """How many uploads one commit takes: up to ``uploads`` of them, or fewer where their
    rows reach ``megabytes`` in memory (docs/lake.md: the measurement behind them)."""

    uploads: int = 16
    megabytes: float = 512.0


def ingest_uploads(
    uploads: Iterable[Path],
    lake: Lake,
    quarantine_store: Path | Store,
    secret: bytes,
    cfg: SegmentConfig | None = None,
    on_upload: Callable[[Path], None] | None = None,
    on_result: Callable[[IngestResult], None] | None = None,
    provenance: Provenance | None = None,
    batching: Batching | None = None,
) -> list[IngestResult]:
    """Ingest each of ``uploads`` (as :func:`discover` lists them), in order, committed
    in batches (:class:`Batching`); whatever one upload does, the others are ingested."""
    uploads = list(uploads)
    store = Store.of(quarantine_store)
    batching = batching or Batching()
    _refuse_nested(uploads, lake, store)
    lake.init()
    lake.check_key(key_fingerprint(secret))
    quarantine.sweep(store)
    results: list[IngestResult] = []
    batch: list[Prepared] = []
    pending = Pending()

    def flush() -> None:
        try:
            done = commit(lake, batch)
        except Exception as exc:  # the store is unreachable, the disk full
            why = f"could not be committed ({type(exc).__name__}: {str(exc)[:300]})"
            done = [
                IngestResult(
                    p.result.path,
                    p.result.upload_hash,
                    "failed",
                    p.result.source_format,
                    reason_code="commit_failed",
                    reason=lake_reason(
                        f"{p.result.path.name}: {why}; it stays in the inbox and the next "
                        "run tries again",
                        p.result.path,
                    ),
                )
                for p in batch
            ]
        for res in done:
            results.append(res)
            if on_result:
                on_result(res)
        batch.clear()
        pending.clear()

    for path in uploads:
        if on_upload:
            on_upload(path)
        try:
            p = prepare(path, lake, store, secret, cfg, provenance=provenance, pending=pending)
        except Exception as exc:  # even quarantining failed (disk full, permissions)
            p = Prepared(
                IngestResult(
                    path,
                    "",
                    "failed",
                    reason_code="quarantine_failed",
                    reason=lake_reason(
                        f"{path.name}: could not be quarantined ({type(exc).__name__}: {exc}); "
                        "it stays in the inbox and the next run tries again",
                        path,
                    ),
                )
            )
        if p.rows is not None:
            pending.add(p.rows)
        batch.append(p)
        full = sum(b.rows is not None for b in batch) >= batching.uploads
        if full or sum(b.nbytes for b in batch) >= batching.megabytes * 1e6:
            flush()
    if batch:
        flush()
    return results


def _refuse_nested(uploads: list[Path], lake: Lake, store: Store) -> None:
    """A workspace inside an upload would quarantine itself, recursively: refuse."""
    ours = [p.resolve() for p in (lake.root, store.local_path) if p is not None]
    for up in uploads:
        top = up.resolve() if file_kind(up) != "symlink" else None
        for p in ours:
            if top is not None and (p == top or top in p.parents):
                raise DvseError(
                    f"{up}: holds this workspace's {p.name} folder ({p}); put the workdir "
                    "outside the inbox (or ingest the uploads one by one)"
                )
