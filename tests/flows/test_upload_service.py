"""The upload service end to end, as a phone uses it: the service on 127.0.0.1 (a real
uvicorn server), the lake and incoming/ on a folder or on an S3 server on 127.0.0.1, a
simulated phone sending drives over HTTP; and every refusal, with nothing written."""

from __future__ import annotations

import time
import zipfile
from pathlib import Path

import httpx
import pyarrow.compute as pc
import pytest

from flows.upload_service.client import Phone, UploadError

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def drives(tmp_path_factory) -> dict[str, Path]:
    """Two simulated drives as a phone sends them (a zipped canonical export, an 11 MB
    GnssLogger log: two parts), and a bad one (a zip of something else)."""
    from pipeline.simulate.config import FleetConfig, TripConfig
    from pipeline.simulate.fleet import plan_fleet, simulate_fleet

    root = tmp_path_factory.mktemp("phone")
    cfg = FleetConfig(trips=TripConfig(minutes=(4.0, 6.0), min_minutes=3.0))
    simulate_fleet(plan_fleet(2, 0.1, 5, "mixed", cfg), cfg, root / "sim", jobs=1)
    folder = next(p for p in (root / "sim").iterdir() if p.is_dir())
    log = next((root / "sim").glob("*_gnss_log_*.txt"))
    out = {"canonical": root / "drive.zip", "gnsslogger": log, "bad": root / "bad.zip"}
    with zipfile.ZipFile(out["canonical"], "w") as z:
        for f in sorted(folder.iterdir()):
            z.write(f, f"{folder.name}/{f.name}")
    with zipfile.ZipFile(out["bad"], "w") as z:
        z.writestr("notes/readme.csv", "what,is,this\n1,2,3\n")
    return out


def _settings(tmp_path, backend, **uploads):
    from pipeline.settings import load_settings

    env = {"workdir": tmp_path / "w"}
    s = load_settings(**env)
    lake = {"uri": backend.lake_uri, "quarantine_uri": backend.quarantine_uri}
    up = {"public_url": f"http://127.0.0.1:{uploads.pop('port')}", **uploads}
    if backend.s3 is not None:
        o = backend.s3
        s3 = {
            "endpoint_url": o.endpoint,
            "region": o.REGION,
            "access_key_id": o.KEY,
            "secret_access_key": o.SECRET,
        }
        lake["s3"] = s3
        up["incoming_uri"] = backend.lake_uri.rsplit("/", 1)[0] + "/incoming"
    return s.model_copy(
        update={
            "lake": s.lake.model_validate({**s.lake.model_dump(), **lake}),
            "uploads": s.uploads.model_validate({**s.uploads.model_dump(), **up}),
        }
    )


@pytest.fixture
def service(tmp_path, backend):
    """``start(**uploads settings)``: the service running, with two devices."""
    from flows.upload_service.app import Running, free_port
    from flows.upload_service.ingestion import open_registry
    from pipeline.anonymize import pseudonym

    running = []

    def start(**uploads):
        settings = _settings(tmp_path, backend, port=free_port(), **uploads)
        registry = open_registry(settings)
        secret = settings.secret_bytes()
        tokens = {
            name: registry.add_device(
                pseudonym(secret, "driver", f"account-{name}"),
                pseudonym(secret, "device", f"dev-{name}"),
                f"dev-{name}",
            )
            for name in ("a", "b")
        }
        port = int(settings.uploads.public_url.rsplit(":", 1)[1])
        svc = Running(settings, port=port).__enter__()
        running.append(svc)
        return svc, settings, registry, tokens

    yield start
    for svc in running:
        svc.__exit__(None, None, None)


def _lake_uploads(settings) -> int:
    lake = settings.open_lake().init()
    return lake.count("uploads")


def _incoming(settings) -> dict:
    from flows.upload_service.ingestion import open_incoming

    return open_incoming(settings).objects()


def test_a_phone_uploads_three_drives_and_the_lake_holds_exactly_the_good_ones(service, drives):
    svc, settings, registry, tokens = service()
    phone = Phone(svc.url, tokens["a"])
    ids = {name: phone.upload(path) for name, path in drives.items()}
    again = phone.complete(ids["canonical"])  # completing again: a no-op
    assert again["upload_id"] == ids["canonical"]
    svc.drain()
    st = {name: phone.wait(i, timeout=120) for name, i in ids.items()}
    assert st["canonical"]["status"] == "ingested" and st["canonical"]["trajectories"] >= 1
    assert st["gnsslogger"]["status"] == "ingested" and st["gnsslogger"]["trajectories"] >= 1
    assert st["bad"]["status"] == "quarantined" and st["bad"]["reason_code"]
    assert set(st["bad"]) == {
        "upload_id",
        "status",
        "reason_code",
        "trajectories",
        "parts_received",
    }  # no content, no coordinates
    assert phone.complete(ids["canonical"])["status"] == "ingested"  # still a no-op

    lake = settings.open_lake().init()
    assert lake.count("uploads") == 3  # the one completed twice is one upload
    traj = lake.read("trajectories", columns=["upload_hash", "driver_pseudonym"])
    good = {registry.upload(ids[n]).upload_hash for n in ("canonical", "gnsslogger")}
    assert set(traj.column("upload_hash").to_pylist()) == good
    assert traj.num_rows == st["canonical"]["trajectories"] + st["gnsslogger"]["trajectories"]
    # the token's driver, whatever the files say (the canonical export's metadata names
    # another account): one pseudonym, and no raw id in the lake
    assert set(traj.column("driver_pseudonym").to_pylist()) == {
        registry.device("dev-a").driver_pseudonym
    }
    q = lake.read("uploads", pc.field("status") == "quarantined", ["reason"])
    assert q.num_rows == 1
    assert _incoming(settings) == {}  # every original moved out to ingested/

    other = Phone(svc.url, tokens["b"])
    with pytest.raises(UploadError) as err:
        other.status(ids["canonical"])
    assert err.value.status == 404
    phone.close()
    other.close()


def test_an_interrupted_upload_resumes_with_the_parts_that_did_not_arrive(service, drives):
    svc, settings, _, tokens = service(trigger="none")
    phone = Phone(svc.url, tokens["a"])
    path = drives["gnsslogger"]
    started = phone.start(path)
    assert len(started["parts"]) == 2
    phone.send_parts(path, started, only={1})  # the connection drops after part 1
    assert phone.status(started["upload_id"])["parts_received"] == [1]
    with pytest.raises(UploadError) as err:  # complete too early: says which part is missing
        phone.complete(started["upload_id"])
    assert err.value.status == 400 and "part 2" in str(err.value)
    sent = phone.resume(path, started)
    assert sent == started["parts"][1]["length"]  # only the missing part is sent again
    assert phone.complete(started["upload_id"])["status"] == "pending"  # trigger none
    # the scheduled ingest catches what no trigger handed over: one listing, no hashing
    from flows.upload_service.ingestion import ingest_upload_id, scan

    found = scan(settings)
    assert found.queued == [started["upload_id"]] and found.unknown == []
    assert ingest_upload_id(started["upload_id"], settings)["status"] == "ingested"
    assert ingest_upload_id(started["upload_id"], settings)["status"] == "ingested"  # no-op
    assert scan(settings).queued == []
    assert _lake_uploads(settings) == 1
    phone.close()


def test_refusals_write_nothing(service, drives, backend):
    svc, settings, registry, tokens = service(max_megabytes=20.0, uploads_per_hour=2)
    path = drives["canonical"]
    anon = httpx.Client(timeout=30)
    # no token, a malformed one, an unknown one: 401 on every endpoint
    for headers in ({}, {"Authorization": "Basic x"}, {"Authorization": "Bearer dvse_nope"}):
        r = anon.post(
            f"{svc.url}/v1/uploads", json={"size": 10, "filename": "a.zip"}, headers=headers
        )
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        assert anon.get(f"{svc.url}/v1/uploads/x", headers=headers).status_code == 401
        assert anon.post(f"{svc.url}/v1/uploads/x/complete", headers=headers).status_code == 401

    phone = Phone(svc.url, tokens["a"])
    other = Phone(svc.url, tokens["b"])
    # another device's upload: 404 for status and complete
    started = phone.start(path)
    phone.send_parts(path, started)
    for call in (other.status, other.complete):
        with pytest.raises(UploadError) as err:
            call(started["upload_id"])
        assert err.value.status == 404

    # over the size limit: refused before any URL is handed out
    r = phone.http.post(f"{svc.url}/v1/uploads", json={"size": 21_000_000, "filename": "a.zip"})
    assert r.status_code == 413
    # a part larger than declared (a phone lying about the size): the local store stops
    # it at the PUT; on S3 the service refuses it at complete and drops the parts
    small = phone._ok(
        phone.http.post(f"{svc.url}/v1/uploads", json={"size": 100, "filename": "a.zip"})
    )
    r = phone.parts.put(small["parts"][0]["url"], content=path.read_bytes())
    if backend.s3 is None:
        assert r.status_code == 413
    else:
        with pytest.raises(UploadError) as err:
            phone.complete(small["upload_id"])
        assert err.value.status == 413
        assert phone.status(small["upload_id"])["status"] == "rejected"

    # the refused part's bytes are gone: no part file, no open multipart upload
    from flows.upload_service.ingestion import open_incoming

    if backend.s3 is None:
        parts = settings.incoming_store().local_path / ".parts" / small["upload_id"]
        assert not parts.exists() or not any(parts.iterdir())
    else:
        inc = open_incoming(settings)
        bucket, _ = inc._bucket_key("")
        open_ids = {
            u["UploadId"]
            for u in inc._s3().list_multipart_uploads(Bucket=bucket).get("Uploads", [])
        }
        assert registry.upload(small["upload_id"]).multipart_id not in open_ids

    # more uploads an hour than the device may start
    r = phone.http.post(f"{svc.url}/v1/uploads", json={"size": 10, "filename": "a.zip"})
    assert r.status_code == 429 and int(r.headers["retry-after"]) > 0

    # a revoked token: 401 from its next request on, its own upload included
    mine = other.start(path)
    other.send_parts(path, mine)
    assert registry.revoke("dev-b")
    for call in (other.status, other.complete):
        with pytest.raises(UploadError) as err:
            call(mine["upload_id"])
        assert err.value.status == 401
    r = other.http.post(f"{svc.url}/v1/uploads", json={"size": 10, "filename": "a.zip"})
    assert r.status_code == 401

    svc.drain()  # anything wrongly accepted would be ingested by now
    assert _lake_uploads(settings) == 0  # nothing refused reached the lake
    assert _incoming(settings) == {}
    for p in (phone, other):
        p.close()
    anon.close()


def test_more_requests_a_minute_than_allowed_is_429(service):
    svc, _, _, tokens = service(requests_per_minute=3)
    phone = Phone(svc.url, tokens["a"])
    codes = [phone.http.get(f"{svc.url}/v1/uploads/nope").status_code for _ in range(4)]
    assert codes[:3] == [404, 404, 404] and codes[3] == 429
    other = Phone(svc.url, tokens["b"])  # per device: another one is not slowed
    assert other.http.get(f"{svc.url}/v1/uploads/nope").status_code == 404
    phone.close()
    other.close()


def test_two_completes_at_once_join_the_parts_once(service, drives):
    from concurrent.futures import ThreadPoolExecutor

    svc, settings, _, tokens = service(trigger="none")
    phone = Phone(svc.url, tokens["a"])
    started = phone.start(drives["gnsslogger"])
    phone.send_parts(drives["gnsslogger"], started)
    with ThreadPoolExecutor(4) as pool:
        codes = list(
            pool.map(
                lambda _: (
                    phone.http.post(
                        f"{svc.url}/v1/uploads/{started['upload_id']}/complete"
                    ).status_code
                ),
                range(4),
            )
        )
    assert set(codes) == {202}, codes  # each: pending, none a server error
    assert list(_incoming(settings)) == [started["upload_id"]]
    phone.close()


def test_an_expired_url_is_refused(service, drives, backend):
    from flows.upload_service.ingestion import open_incoming
    from flows.upload_service.registry import UPLOADS

    svc, settings, registry, tokens = service()
    phone = Phone(svc.url, tokens["a"])
    path = drives["canonical"]
    started = phone.start(path)
    upload_id = started["upload_id"]
    if backend.s3 is None:
        # the URL as the service signed it an hour ago: its expiry is part of the signature
        incoming = open_incoming(settings)
        past = int(time.time()) - 3600
        url = (
            f"{svc.url}/v1/uploads/{upload_id}/parts/1?expires={past}"
            f"&signature={incoming.signature(upload_id, 1, past)}"
        )
        assert phone.parts.put(url, content=path.read_bytes()).status_code == 403
        forged = started["parts"][0]["url"].replace("expires=", "expires=9")
        assert phone.parts.put(forged, content=path.read_bytes()).status_code == 403
    else:
        # the S3 server here (moto) does not check a presigned URL's expiry: the service
        # does, at complete, from when each part arrived
        phone.send_parts(path, started)
        with registry.engine.begin() as c:
            c.execute(
                UPLOADS.update()
                .where(UPLOADS.c.upload_id == upload_id)
                .values(expires_at=time.time() - 60)
            )
        with pytest.raises(UploadError) as err:
            phone.complete(upload_id)
        assert err.value.status == 403 and "expired" in str(err.value)
    assert _lake_uploads(settings) == 0
    assert _incoming(settings) == {}
    phone.close()


def test_ingestion_killed_after_the_lake_commit_ends_as_ingested_on_the_rerun(
    service, drives, monkeypatch
):
    """Killed between the lake's commit and the service's record: the rerun finds the
    hash committed, and these bytes are this upload's: ingested, not a duplicate; a
    second upload of the same bytes is the duplicate."""
    from flows.upload_service import ingestion
    from flows.upload_service.registry import Registry

    svc, settings, _, tokens = service(trigger="none")
    phone = Phone(svc.url, tokens["a"])
    first = phone.upload(drives["canonical"])
    real = Registry.finish

    def killed(self, *a, **k):
        raise SystemExit("killed")

    monkeypatch.setattr(Registry, "finish", killed)
    with pytest.raises(SystemExit):
        ingestion.ingest_upload_id(first, settings)
    monkeypatch.setattr(Registry, "finish", real)
    assert _lake_uploads(settings) == 1  # committed before the kill
    assert phone.status(first)["status"] == "pending"
    assert ingestion.ingest_upload_id(first, settings)["status"] == "ingested"
    second = phone.upload(drives["canonical"])
    assert ingestion.ingest_upload_id(second, settings)["status"] == "duplicate"
    assert phone.status(first)["trajectories"] >= 1
    assert _lake_uploads(settings) == 1
    phone.close()


def test_dvse_devices_add_list_revoke(tmp_path, capsys, monkeypatch):
    import json
    import sqlite3

    from flows.cli import main

    monkeypatch.setenv("DVSE_WORKDIR", str(tmp_path / "ws"))
    assert main(["devices", "list"]) == 2  # no workspace yet: `dvse init` (or `dvse api`)
    assert main(["init"]) == 0
    capsys.readouterr()
    assert (
        main(
            ["devices", "add", "--driver", "kweber@example.org", "--label", "test phone", "--json"]
        )
        == 0
    )
    added = json.loads(capsys.readouterr().out)
    assert added["token"].startswith("dvse_") and added["device_id"].startswith("dev-")
    assert main(["devices", "list", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)
    assert row["device_id"] == added["device_id"] and row["driver_pseudonym"].startswith("dri_")
    assert row["revoked_at"] is None and row["uploads"] == 0
    # neither the account id nor the token is stored
    dump = "\n".join(sqlite3.connect(tmp_path / "ws" / "uploads.db").iterdump())
    assert "kweber" not in dump and added["token"] not in dump
    assert main(["devices", "revoke", added["device_id"]]) == 0
    assert main(["devices", "revoke", added["device_id"]]) == 1
    assert "no such device, or revoked already" in capsys.readouterr().err
    assert main(["api", "--help"]) == 0
    assert "/docs" in capsys.readouterr().out
