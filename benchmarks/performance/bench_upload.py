"""Load test of the upload path: N simulated phones upload at once through the upload
service (on 127.0.0.1) to an S3 server on 127.0.0.1, and a Dask LocalCluster ingests
them; once with 1 worker process, once with 2, on the same uploads.

    python benchmarks/performance/bench_upload.py [--phones 8] [--hours 0.1] [--workers 1,2]

Each phone (a thread) starts its upload, PUTs its parts to the presigned URLs (straight
to the S3 server, not through the service), completes it and polls its status until the
lake decided it. The service runs with ``uploads.trigger = none``; a dispatcher submits
every upload the service queued to the Dask cluster as soon as it is completed (what the
ingest deployment run per upload does in the stack, without Prefect's dispatch, which this
does not measure). Loopback only, bounded: the phones' drives are simulated first.

Reported per number of workers: uploads a minute (first start to last decided), p50 and
p95 from complete to queryable (the status no longer pending: the lake committed it),
CPU seconds per upload in the Dask workers and in this process (service, phones and
dispatcher), and the ingestion throughput (MB of uploads a second while ingesting). The
S3 server is moto's (no MinIO or SeaweedFS package here): its own process, not counted.
Results are saved to benchmarks/results/upload.json.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import threading
import time
import zipfile
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from pipeline.scratch_stores import SECRET, Stores

RESULTS = Path(__file__).resolve().parents[1] / "results"  # benchmarks/results

os.environ.setdefault("DO_NOT_TRACK", "true")
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")


def phone_files(base: Path, phones: int, hours: float) -> list[Path]:
    """One drive per phone as a phone sends it: a zipped export or a GnssLogger log."""
    from pipeline.simulate.config import FleetConfig, TripConfig
    from pipeline.simulate.fleet import plan_fleet, simulate_fleet

    cfg = FleetConfig(trips=TripConfig(minutes=(4.0, 8.0), min_minutes=3.0))
    sim = base / "sim"
    simulate_fleet(plan_fleet(phones, hours, 11, "mixed", cfg), cfg, sim, jobs=0)
    out = []
    for entry in sorted(sim.iterdir()):
        if entry.name.endswith((".truth.parquet", ".upload.json")):
            continue  # a phone sends its export alone (no simulator truth, no envelope)
        if entry.is_dir():
            z = base / f"{entry.name}.zip"
            with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
                for f in sorted(entry.iterdir()):
                    zf.write(f, f"{entry.name}/{f.name}")
            out.append(z)
        elif entry.suffix in (".txt", ".zip"):
            out.append(entry)
    return out[:phones]


def settings_for(stores: Stores, port: int, workdir: Path):
    from pipeline.settings import load_settings

    lake_uri, _ = stores.new("s3")
    bucket = lake_uri.split("/")[2]
    s3 = stores.s3()
    s = load_settings(workdir=workdir, secret=SECRET.decode())
    s3_fields = {
        "endpoint_url": s3.endpoint_url,
        "region": s3.region,
        "access_key_id": s3.access_key_id,
        "secret_access_key": s3.secret_access_key,
    }
    return s.model_copy(
        update={
            "lake": s.lake.model_validate(
                {**s.lake.model_dump(), "uri": lake_uri, "s3": s3_fields}
            ),
            "uploads": s.uploads.model_validate(
                {
                    **s.uploads.model_dump(),
                    "incoming_uri": f"s3://{bucket}/incoming",
                    "public_url": f"http://127.0.0.1:{port}",
                    "trigger": "none",
                    "uploads_per_hour": 10_000,
                    "requests_per_minute": 100_000,
                }
            ),
        }
    )


def run(stores: Stores, files: list[Path], workers: int, base: Path) -> dict:
    from distributed import Client, LocalCluster

    from flows.upload_service.app import Running, free_port
    from flows.upload_service.client import Phone
    from flows.upload_service.ingestion import ingest_upload_id, open_registry

    port = free_port()
    settings = settings_for(stores, port, base / f"w{workers}")
    registry = open_registry(settings)
    tokens = [registry.add_device(f"drv_{i}", f"dev_{i}", f"dev-{i}") for i in range(len(files))]
    cluster = LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None
    )
    client = Client(cluster)
    client.run(lambda: __import__("torch").set_num_threads(1))
    cpu0 = sum(client.run(time.process_time).values())
    submitted: dict[str, object] = {}
    stop = threading.Event()

    def dispatch() -> None:  # what the per-upload deployment run does in the stack
        while not stop.is_set():
            for rec in registry.queued():
                if rec.upload_id not in submitted:
                    submitted[rec.upload_id] = client.submit(
                        ingest_upload_id, rec.upload_id, settings, pure=False
                    )
            time.sleep(0.05)

    rows = []

    def phone(i: int) -> dict:
        p = Phone(f"http://127.0.0.1:{port}", tokens[i])
        try:
            t0 = time.perf_counter()
            upload_id = p.upload(files[i])
            t1 = time.perf_counter()
            st = p.wait(upload_id, timeout=1800, every=0.1)
            t2 = time.perf_counter()
            return {
                "upload": upload_id,
                "status": st["status"],
                "send_s": t1 - t0,
                "to_queryable_s": t2 - t1,
                "bytes": files[i].stat().st_size,
            }
        finally:
            p.close()

    my_cpu0 = time.process_time()
    with Running(settings, port=port):
        d = threading.Thread(target=dispatch, daemon=True)
        d.start()
        t_start = time.perf_counter()
        with ThreadPoolExecutor(len(files)) as pool:
            rows = list(pool.map(phone, range(len(files))))
        wall = time.perf_counter() - t_start
        stop.set()
        d.join()
    my_cpu = time.process_time() - my_cpu0
    worker_cpu = sum(client.run(time.process_time).values()) - cpu0
    client.close()
    cluster.close()
    lake = settings.open_lake()
    lat = np.array([r["to_queryable_s"] for r in rows])
    mb = sum(r["bytes"] for r in rows) / 1e6
    ingest_wall = max(r["send_s"] + r["to_queryable_s"] for r in rows) - min(
        r["send_s"] for r in rows
    )
    return {
        "workers": workers,
        "phones": len(files),
        "megabytes": round(mb, 1),
        "statuses": {s: sum(r["status"] == s for r in rows) for s in {r["status"] for r in rows}},
        "lake_uploads": lake.count("uploads"),
        "wall_s": round(wall, 2),
        "uploads_per_min": round(len(files) / wall * 60, 1),
        "p50_complete_to_queryable_s": round(float(np.percentile(lat, 50)), 2),
        "p95_complete_to_queryable_s": round(float(np.percentile(lat, 95)), 2),
        "worker_cpu_s_per_upload": round(worker_cpu / len(files), 2),
        "service_cpu_s_per_upload": round(my_cpu / len(files), 3),
        "ingest_mb_per_s": round(mb / ingest_wall, 2),
    }


def report(out: dict) -> str:
    cols = [
        ("workers", "Dask workers"),
        ("uploads_per_min", "uploads/min"),
        ("p50_complete_to_queryable_s", "p50 complete→queryable s"),
        ("p95_complete_to_queryable_s", "p95 s"),
        ("worker_cpu_s_per_upload", "worker CPU s/upload"),
        ("service_cpu_s_per_upload", "service+phones CPU s/upload"),
        ("ingest_mb_per_s", "MB/s ingested"),
    ]
    lines = [
        f"{out['phones']} phones, {out['megabytes']} MB of uploads, {os.cpu_count()} cores "
        f"({out['date']})",
        "",
        "| " + " | ".join(c[1] for c in cols) + " |",
        "|" + "---|" * len(cols),
    ]
    for r in out["runs"]:
        lines.append("| " + " | ".join(str(r[c[0]]) for c in cols) + " |")
    if len(out["runs"]) >= 2:
        a, b = out["runs"][0], out["runs"][-1]
        lines.append("")
        lines.append(
            f"{b['workers']} workers against {a['workers']}: "
            f"{b['uploads_per_min'] / a['uploads_per_min']:.2f}x the uploads a minute, "
            f"p95 {b['p95_complete_to_queryable_s'] / a['p95_complete_to_queryable_s']:.2f}x"
        )
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--phones", type=int, default=8, help="simulated phones, one upload each")
    ap.add_argument("--hours", type=float, default=0.1, help="driving hours per phone")
    ap.add_argument("--workers", default="1,2", help="Dask worker counts to compare")
    ap.add_argument("--report", type=Path, help="print the table of a saved upload.json")
    args = ap.parse_args()
    if args.report:
        print(report(json.loads(args.report.read_text())))
        return
    stores = Stores(["s3"])
    base = Path(tempfile.mkdtemp(prefix="dvse-bench-upload-"))
    try:
        files = phone_files(base, args.phones, args.hours)
        out = {
            "date": time.strftime("%Y-%m-%d"),
            "phones": len(files),
            "megabytes": round(sum(f.stat().st_size for f in files) / 1e6, 1),
            "runs": [],
        }
        for w in [int(x) for x in args.workers.split(",")]:
            r = run(stores, files, w, base)
            print(json.dumps(r), flush=True)
            out["runs"].append(r)
        RESULTS.mkdir(exist_ok=True)
        (RESULTS / "upload.json").write_text(json.dumps(out, indent=2) + "\n")
        print(report(out))
    finally:
        stores.close()


if __name__ == "__main__":
    main()
