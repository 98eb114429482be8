"""The lake at scale, on a local folder and on S3: splits and queries as the lake grows
(before and after ``optimize``), one upload's ingestion, concurrent writers, and how many
uploads one commit should take.

    python benchmarks/performance/bench_lake.py                    # everything (~15 min, 2 cores)
    python benchmarks/performance/bench_lake.py --quick            # small sizes, a few minutes
    python benchmarks/performance/bench_lake.py --baseline HEAD~1  # + the previous commit
    python benchmarks/performance/bench_lake.py --only scale --backends local

S3 is a real S3 server process on 127.0.0.1 (moto's, from PyPI; no MinIO here), in its
own process: a Python server, so its absolute latencies say little about MinIO or AWS,
and on 2 cores it competes with the benchmark for the CPU; the local/S3 ratios show an
upper bound of what the object store's round trips cost. Sections:

* scale: synthetic lakes of N trajectories (one upload each, committed 16 per commit as
  ``dvse ingest`` batches them; on S3 made on disk and copied, files and log);
  ``pipeline.splits.assign`` (the trajectory split, the catalog views over the Delta
  tables) and a ``dvse query`` (the sandboxed connection, a
  join of gnss and trajectories), best of 3 with a fresh ``Lake`` each (the snapshot
  load counts), before and after ``Lake.optimize``. Goal: the split's cost per window at
  6400 within 1.2x of its cost at 100 after optimize. With ``--baseline``, the same
  split on the old layout by the previous commit's code.
* ingest: one 1-hour 200 Hz canonical upload, ``ingest_path`` in a fresh process (its
  own elapsed time, best of 3), on each backend; with ``--baseline`` the previous
  commit's code too. Goal: local no slower than the previous commit.
* writers: 1, 2, 4 processes committing one small upload at a time to the same lake
  (trajectories, gnss, manifest: three Delta commits); latency of an upload's commit and
  uploads/s in all; every upload checked present once.
* batching: 32 small uploads (one 4-6 minute trip each) ingested with 1, 4, 16, 32
  uploads per commit: wall time, log entries written and log bytes.
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

from pipeline.scratch_stores import SECRET, Stores

ROOT = Path(__file__).resolve().parents[2]
RESULTS = ROOT / "benchmarks" / "results"
QUERY = (
    "SELECT t.device_pseudonym, count(*) AS seconds, avg(g.speed_mps) AS mean_speed "
    "FROM gnss AS g JOIN trajectories AS t USING (trajectory_id) GROUP BY 1 ORDER BY 1"
)


def _best(fn, repeat: int = 3) -> tuple[float, object]:
    best, out = float("inf"), None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


# ------------------------------------------------------------------------------- scale
def bench_scale(stores: Stores, backends: list[str], scales: list[int]) -> list[dict]:
    from pipeline import query_sandbox
    from pipeline.simulate.synthetic_lake import make_lake
    from pipeline.splits import assign

    rows = []
    for backend in backends:
        for n in scales:
            uri, _ = stores.new(backend)
            t0 = time.perf_counter()
            if backend == "local":
                make_lake(uri, n_traj=n, n_devices=50)
            else:  # made on disk, then copied: the same files and log, without moto's
                # listing (a Python scan of every key) slowing 400 commits to an hour
                local, _ = stores.new("local")
                make_lake(local, n_traj=n, n_devices=50)
                stores.upload(local, uri)
            build = time.perf_counter() - t0

            def split(uri=uri):
                return assign(stores.lake(uri), "trajectory", seed=1)

            def query(uri=uri):
                con = query_sandbox.connect(stores.lake(uri))
                query_sandbox.check(con, QUERY)
                return con.sql(QUERY).fetchall()

            for state in ("before", "after"):
                if state == "after":
                    t0 = time.perf_counter()
                    stores.lake(uri).optimize()
                    build = time.perf_counter() - t0
                split()  # warm-up: DuckDB, the page cache
                s_wall, s = _best(split)
                q_wall, _ = _best(query)
                lake = stores.lake(uri)
                rows.append(
                    {
                        "backend": backend,
                        "trajectories": n,
                        "optimize": state,
                        "gnss_files": lake.files("gnss").num_rows,
                        "windows": s.table.num_rows,
                        "split_s": s_wall,
                        "split_us_per_window": s_wall / s.table.num_rows * 1e6,
                        "query_s": q_wall,
                        "prepare_s": build,
                    }
                )
                print(
                    f"  scale {backend} {n} {state}: split {s_wall:.3f} s "
                    f"({rows[-1]['split_us_per_window']:.1f} µs/window), query {q_wall:.3f} s",
                    file=sys.stderr,
                )
    return rows


def bench_scale_baseline(worktree: Path, scales: list[int]) -> list[dict]:
    """The previous commit's split on its own (old-layout) lake, in its own process."""
    code = (
        "import json, sys, tempfile, time\n"
        "from pathlib import Path\n"
        "import importlib\n"
        "from pipeline.splits import assign\n"
        "try:\n"
        "    from pipeline.simulate.synthetic_lake import make_lake\n"
        "except ImportError:  # a commit from before it left tests/pipeline/splits/conftest.py\n"
        "    make_lake = importlib.import_module('tests.pipeline.splits.conftest').make_lake\n"
        "out = []\n"
        "for n in map(int, sys.argv[1:]):\n"
        "    with tempfile.TemporaryDirectory() as d:\n"
        "        lake = make_lake(Path(d) / 'lake', n_traj=n, n_devices=50)\n"
        "        assign(lake, 'trajectory', seed=0)\n"
        "        best = 1e9\n"
        "        for _ in range(3):\n"
        "            t0 = time.perf_counter(); s = assign(lake, 'trajectory', seed=1)\n"
        "            best = min(best, time.perf_counter() - t0)\n"
        "        out.append({'trajectories': n, 'windows': s.table.num_rows, 'split_s': best})\n"
        "print(json.dumps(out))\n"
    )
    proc = _old_python(worktree, ["-c", code, *map(str, scales)])
    rows = json.loads(proc.stdout.strip().splitlines()[-1])
    for r in rows:
        r["split_us_per_window"] = r["split_s"] / r["windows"] * 1e6
    return rows


# ------------------------------------------------------------------------------ ingest
def _upload(base: Path, minutes: float) -> Path:
    from pipeline.simulate.config import FleetConfig, GnssConfig, SensorConfig, TripConfig
    from pipeline.simulate.fleet import plan_fleet, simulate_fleet

    cfg = FleetConfig(
        sensors=SensorConfig(imu_rate_hz=200.0),
        trips=TripConfig(minutes=(minutes, minutes), min_minutes=1),
        gnss=GnssConfig(outages_per_hour=1.0),
    )
    inbox = base / "upload"
    summary = simulate_fleet(plan_fleet(1, minutes / 60, 2, "canonical", cfg), cfg, inbox, jobs=1)
    return inbox / summary.trips[0].upload


def child_ingest(upload: Path, lake_uri: str, quarantine_uri: str) -> None:
    import pandas  # noqa: F401  (see OLD_INGEST)

    from pipeline.ingest import ingest_path
    from pipeline.lake import Lake
    from pipeline.storage import S3Options, Store

    s3 = S3Options()  # from the AWS_* environment
    lake = Lake(lake_uri, s3).init()
    t0 = time.perf_counter()
    res = ingest_path(upload, lake, Store(quarantine_uri, s3), SECRET)
    elapsed = time.perf_counter() - t0
    if res.status != "ingested":
        raise SystemExit(f"ingest failed: {res.reason}")
    print(elapsed)


# Both children import pandas before their clock starts: pyarrow imports it at its first
# fill_null, which the old code's lake opening (pq.write_table) did before the clock, and
# the new code's does not; the process time counts it for both.
OLD_INGEST = (
    "import sys, time\n"
    "import pandas\n"
    "from pathlib import Path\n"
    "from pipeline.ingest import ingest_path\n"
    "from pipeline.lake import Lake\n"
    "w = Path(sys.argv[2])\n"
    "lake = Lake(w / 'lake').init()\n"
    "t0 = time.perf_counter()\n"
    "r = ingest_path(Path(sys.argv[1]), lake, w / 'quarantine', {secret!r})\n"
    "print(time.perf_counter() - t0)\n"
    "assert r.status == 'ingested', r.reason\n"
)


def _timed(run) -> tuple[float, float]:
    """(the process's wall time, from start to exit; ingest_path's own, as it printed)."""
    t0 = time.perf_counter()
    proc = run()
    return time.perf_counter() - t0, float(proc.stdout.strip().splitlines()[-1])


def bench_ingest(stores, backends, upload: Path, worktree: Path | None, repeat: int) -> list[dict]:
    """Fresh processes, alternating the codes so that the shared machine's load falls on
    both alike; best of ``repeat`` each."""
    from pipeline.files import tree_size

    mb = tree_size(upload) / 1e6
    runs: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for _ in range(repeat):
        for backend in backends:
            uri, q = stores.new(backend)

            def new(uri=uri, q=q):
                proc = subprocess.run(
                    [sys.executable, __file__, "--child", "ingest", str(upload), uri, q],
                    capture_output=True,
                    text=True,
                    env={**os.environ, **stores.env()},
                    check=False,
                )
                if proc.returncode:
                    raise SystemExit(proc.stderr[-2000:])
                return proc

            runs.setdefault(("this commit", backend), []).append(_timed(new))
        if worktree is not None:
            work = stores.base / f"old-{len(runs.get(('previous commit', 'local'), []))}"
            code = OLD_INGEST.format(secret=SECRET)
            args = ["-c", code, str(upload), str(work)]
            timed = _timed(lambda args=args: _old_python(worktree, args))
            runs.setdefault(("previous commit", "local"), []).append(timed)
            shutil.rmtree(work, ignore_errors=True)
    rows = []
    for (code, backend), times in runs.items():
        wall = min(t[0] for t in times)
        own = min(t[1] for t in times)
        rows.append(
            {"code": code, "backend": backend, "mb": mb, "process_s": wall, "ingest_s": own}
        )
    for r in rows:
        r["mb_per_s"] = r["mb"] / r["ingest_s"]
    return rows


# ----------------------------------------------------------------------------- writers
def child_writer(lake_uri: str, writer: int, n: int) -> None:
    """Commit ``n`` one-trajectory uploads, one commit_uploads each; print latencies."""
    import numpy as np

    from pipeline.lake import Lake, UploadRows, arrow_table
    from pipeline.storage import S3Options

    lake = Lake(lake_uri, S3Options()).init()
    latencies = []
    start = time.time()
    for i in range(n):
        h = f"{writer:08x}{i:056x}"
        tid = f"w{writer}t{i}"
        n_sec = 60
        traj = {
            "trajectory_id": [tid],
            "upload_hash": [h],
            "day": ["2026-03-01"],
            "n_seconds": [n_sec],
        }
        gnss = {
            "trajectory_id": [tid] * n_sec,
            "upload_hash": [h] * n_sec,
            "day": ["2026-03-01"] * n_sec,
            "sec": np.arange(n_sec, dtype=np.int32),
            "labeled": np.ones(n_sec, bool),
            "speed_mps": np.full(n_sec, 10.0, np.float32),
        }
        manifest = {
            "upload_hash": h,
            "day": "2026-03-01",
            "status": "ingested",
            "n_trajectories": 1,
        }
        rows = UploadRows(
            h,
            manifest,
            {"trajectories": arrow_table("trajectories", traj), "gnss": arrow_table("gnss", gnss)},
        )
        t0 = time.perf_counter()
        lake.commit_uploads([rows])
        latencies.append(time.perf_counter() - t0)
    print(json.dumps({"latencies": latencies, "start": start, "end": time.time()}))


def bench_writers(stores, backends, per_writer: int) -> list[dict]:
    rows = []
    for backend in backends:
        for k in (1, 2, 4):
            uri, _ = stores.new(backend)
            stores.lake(uri).init()
            procs = [
                subprocess.Popen(
                    [sys.executable, __file__, "--child", "writer", uri, str(w), str(per_writer)],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                    env={**os.environ, **stores.env()},
                )
                for w in range(k)
            ]
            outs = [p.communicate() for p in procs]
            if any(p.returncode for p in procs):
                raise SystemExit("\n".join(o[1][-1500:] for o in outs))
            got = [json.loads(o[0].strip().splitlines()[-1]) for o in outs]
            lat = sorted(x for g in got for x in g["latencies"])
            # from the first writer's first commit to the last one's last (no start-up)
            wall = max(g["end"] for g in got) - min(g["start"] for g in got)
            con = stores.lake(uri).connect()
            n_up, n_distinct = con.sql(
                "SELECT count(*), count(DISTINCT upload_hash) FROM uploads"
            ).fetchall()[0]
            n_gnss = con.sql("SELECT count(*) FROM gnss").fetchall()[0][0]
            assert n_up == n_distinct == k * per_writer and n_gnss == 60 * k * per_writer
            rows.append(
                {
                    "backend": backend,
                    "writers": k,
                    "uploads": k * per_writer,
                    "median_s": statistics.median(lat),
                    "p90_s": lat[int(0.9 * (len(lat) - 1))],
                    "uploads_per_s": k * per_writer / wall,
                    "exactly_once": True,
                }
            )
            print(f"  writers {backend} {k}: median {rows[-1]['median_s']:.3f} s", file=sys.stderr)
    return rows


# ---------------------------------------------------------------------------- batching
def _log(stores: Stores, uri: str) -> tuple[int, int]:
    """(log entries, log bytes) over the lake's tables."""
    import pyarrow.fs as pafs

    from pipeline.storage import Store

    fs, base = Store(uri, stores.s3() if uri.startswith("s3://") else None).filesystem()
    infos = fs.get_file_info(pafs.FileSelector(base, recursive=True))
    logs = [i for i in infos if "/_delta_log/" in i.path and i.type == pafs.FileType.File]
    return sum(i.path.endswith(".json") for i in logs), sum(i.size for i in logs)


def _small_uploads(out: Path, drivers: int) -> Path:
    """A mixed-format inbox of ``drivers`` drivers' 4-6 minute trips (about one each)."""
    from pipeline.simulate.config import FleetConfig, GnssConfig, TripConfig
    from pipeline.simulate.fleet import plan_fleet, simulate_fleet

    cfg = FleetConfig(
        trips=TripConfig(minutes=(4.0, 6.0), min_minutes=2.0),
        gnss=GnssConfig(outages_per_hour=6.0),
    )
    simulate_fleet(plan_fleet(drivers, 0.08, 5, "mixed", cfg), cfg, out, jobs=1, as_zip=False)
    return out


def bench_batching(stores, backends, inbox: Path) -> list[dict]:
    from pipeline.ingest import Batching, discover, ingest_uploads

    uploads = discover([inbox])
    rows = []
    for backend in backends:
        for per in (1, 4, 16, 32):
            uri, q = stores.new(backend)
            lake = stores.lake(uri).init()
            entries0, bytes0 = _log(stores, uri)
            from pipeline.storage import Store

            store = Store(q, stores.s3() if q.startswith("s3://") else None)
            t0 = time.perf_counter()
            res = ingest_uploads(uploads, lake, store, SECRET, batching=Batching(per))
            wall = time.perf_counter() - t0
            entries, nbytes = _log(stores, uri)
            rows.append(
                {
                    "backend": backend,
                    "uploads_per_commit": per,
                    "uploads": len(res),
                    "ingested": sum(r.status == "ingested" for r in res),
                    "wall_s": wall,
                    "log_entries": entries - entries0,
                    "log_kb": (nbytes - bytes0) / 1024,
                }
            )
            print(f"  batching {backend} {per}: {wall:.2f} s", file=sys.stderr)
    return rows


# ------------------------------------------------------------------------------ report
def _old_python(worktree: Path, args: list[str]):
    """Run Python in the baseline's worktree: its own code and its own sql/ (the installed
    package dvse_sql would be this tree's)."""
    shim = worktree.parent / f"{worktree.name}-shim"
    shim.mkdir(exist_ok=True)
    link = shim / "dvse_sql"
    if not link.exists():
        link.symlink_to(worktree / "sql")
    env = {**os.environ, "PYTHONPATH": f"{shim}:{worktree}"}
    proc = subprocess.run(
        [sys.executable, *args], cwd=worktree, env=env, capture_output=True, text=True, check=False
    )
    if proc.returncode:
        raise SystemExit(f"baseline failed:\n{proc.stderr[-2000:]}")
    return proc


def _worktree(ref: str, base: Path) -> Path:
    path = base / "baseline"
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f", str(path), ref],
        check=True,
        capture_output=True,
    )
    return path


def report(out: dict) -> str:
    lines = []
    if out.get("scale"):
        lines += [
            "Split and query as the lake grows (best of 3, a fresh Lake each)",
            "",
            "| backend | trajectories | optimize | gnss files | windows | split s | "
            "µs/window | query s |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for r in out["scale"]:
            lines.append(
                f"| {r['backend']} | {r['trajectories']} | {r['optimize']} | {r['gnss_files']} | "
                f"{r['windows']:,} | {r['split_s']:.3f} | {r['split_us_per_window']:.1f} | "
                f"{r['query_s']:.3f} |"
            )
        for backend in sorted({r["backend"] for r in out["scale"]}):
            for state in ("before", "after"):
                sel = [
                    r for r in out["scale"] if r["backend"] == backend and r["optimize"] == state
                ]
                if len(sel) > 1:
                    ratio = sel[-1]["split_us_per_window"] / sel[0]["split_us_per_window"]
                    goal = " (goal <= 1.2)" if state == "after" else ""
                    # the cost of the windows each size adds: what a fixed cost cannot hide
                    marginal = ", ".join(
                        f"{(b['split_s'] - a['split_s']) / (b['windows'] - a['windows']) * 1e6:.1f}"
                        for a, b in itertools.pairwise(sel)
                    )
                    lines.append(
                        f"\n{backend}, {state} optimize: µs/window at {sel[-1]['trajectories']} "
                        f"/ at {sel[0]['trajectories']} = {ratio:.2f}{goal}; µs per window "
                        f"added between consecutive sizes: {marginal}"
                    )
    if out.get("scale_baseline"):
        lines += ["", "The previous commit's split on its old layout (local)", ""]
        lines += ["| trajectories | windows | split s | µs/window |", "|---|---|---|---|"]
        for r in out["scale_baseline"]:
            lines.append(
                f"| {r['trajectories']} | {r['windows']:,} | {r['split_s']:.3f} | "
                f"{r['split_us_per_window']:.1f} |"
            )
    if out.get("ingest"):
        minutes = out.get("upload_minutes", 60)
        lines += [
            "",
            f"One {minutes:g}-minute 200 Hz canonical upload, a fresh process each (best of "
            f"{out.get('repeat', 3)}; process: start to exit, imports and lake opening "
            "included; ingest: ingest_path alone)",
            "",
        ]
        lines += [
            "| code | backend | upload MB | process s | ingest s | MB/s |",
            "|---|---|---|---|---|---|",
        ]
        for r in out["ingest"]:
            lines.append(
                f"| {r['code']} | {r['backend']} | {r['mb']:.0f} | {r['process_s']:.2f} | "
                f"{r['ingest_s']:.2f} | {r['mb_per_s']:.1f} |"
            )
        now = {r["backend"]: r for r in out["ingest"] if r["code"] == "this commit"}
        old = [r for r in out["ingest"] if r["code"] == "previous commit"]
        if old and "local" in now:
            p = now["local"]["process_s"] / old[0]["process_s"]
            i = now["local"]["ingest_s"] / old[0]["ingest_s"]
            lines.append(
                f"\nlocal, this commit / previous commit: process {p:.2f}, ingest {i:.2f} "
                "(goal <= 1)"
            )
        if "s3" in now and "local" in now:
            ratio = now["s3"]["ingest_s"] / now["local"]["ingest_s"]
            lines.append(f"S3 / local (ingest): {ratio:.2f}")
    if out.get("writers"):
        lines += [
            "",
            "Concurrent writers: one upload per commit (trajectories, gnss, manifest)",
            "",
        ]
        lines += [
            "| backend | writers | uploads | median s | p90 s | uploads/s | exactly once |",
            "|---|---|---|---|---|---|---|",
        ]
        for r in out["writers"]:
            lines.append(
                f"| {r['backend']} | {r['writers']} | {r['uploads']} | {r['median_s']:.3f} | "
                f"{r['p90_s']:.3f} | {r['uploads_per_s']:.1f} | "
                f"{'yes' if r['exactly_once'] else 'NO'} |"
            )
    if out.get("batching"):
        lines += ["", "Uploads per commit (32 small uploads)", ""]
        lines += [
            "| backend | uploads/commit | ingested | wall s | log entries | log KB |",
            "|---|---|---|---|---|---|",
        ]
        for r in out["batching"]:
            lines.append(
                f"| {r['backend']} | {r['uploads_per_commit']} | {r['ingested']} | "
                f"{r['wall_s']:.2f} | {r['log_entries']} | {r['log_kb']:.0f} |"
            )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes: a smoke run")
    ap.add_argument("--backends", default="local,s3", help="comma-separated: local, s3")
    ap.add_argument(
        "--only", default="scale,ingest,writers,batching", help="comma-separated sections"
    )
    ap.add_argument("--baseline", metavar="REF", help="git ref of the code to compare with")
    ap.add_argument("--report", type=Path, help="print the tables of a saved lake.json, no run")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.report:
        print(report(json.loads(args.report.read_text())))
        return
    if args.child:
        if args.child[0] == "ingest":
            child_ingest(Path(args.child[1]), args.child[2], args.child[3])
        else:
            child_writer(args.child[1], int(args.child[2]), int(args.child[3]))
        return
    backends = args.backends.split(",")
    sections = args.only.split(",")
    scales = [25, 100] if args.quick else [100, 400, 1600, 6400]
    stores = Stores(backends)
    worktree = _worktree(args.baseline, stores.base) if args.baseline else None
    out: dict = {"backends": backends, "quick": args.quick, "baseline": args.baseline}
    RESULTS.mkdir(exist_ok=True)

    def save() -> None:  # after each section: a long run that stops keeps what it measured
        (RESULTS / "lake.json").write_text(json.dumps(out, indent=2))

    try:
        if "scale" in sections:
            out["scale"] = bench_scale(stores, backends, scales)
            save()
            if worktree is not None:
                out["scale_baseline"] = bench_scale_baseline(worktree, scales[:3])
                save()
        if "ingest" in sections:
            out["upload_minutes"] = 5.0 if args.quick else 60.0
            out["repeat"] = 1 if args.quick else 3
            upload = _upload(stores.base, out["upload_minutes"])
            out["ingest"] = bench_ingest(stores, backends, upload, worktree, out["repeat"])
            save()
        if "writers" in sections:
            out["writers"] = bench_writers(stores, backends, 3 if args.quick else 10)
            save()
        if "batching" in sections:
            drivers = 8 if args.quick else 32  # one trip each
            inbox = _small_uploads(stores.base / "small", drivers)
            out["batching"] = bench_batching(stores, backends, inbox)
    finally:
        if worktree is not None:
            subprocess.run(
                ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(worktree)],
                check=False,
                capture_output=True,
            )
        stores.close()
    save()
    text = report(out)
    print(text)
    (RESULTS / "lake.md").write_text(text + "\n")


if __name__ == "__main__":
    main()
