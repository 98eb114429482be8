"""The upload service (``dvse api``): how a phone sends a drive.

    POST /v1/uploads                 start an upload (size, file name): its id and one
                                     URL per part (presigned S3 UploadPart URLs, or the
                                     service's own signed URLs on a local store)
    PUT  <part url>                  the bytes of one part (straight to the object store)
    GET  /v1/uploads/{id}            pending | ingested | duplicate | quarantined |
                                     rejected, the reason code, the trajectories; while
                                     pending, the parts that arrived (to resume)
    POST /v1/uploads/{id}/complete   the parts joined into incoming/<id> and handed to
                                     ingestion; completing again changes nothing

Every request but a part PUT (whose URL is its credential, as a presigned URL is) needs
``Authorization: Bearer <device token>`` (``dvse devices add``); an unknown or revoked
token is 401, another device's upload 404 (its existence is nobody else's business), an
upload over the device's size limit 413, more uploads per hour than it may start 429.
No endpoint lists or returns anyone's data: a device sees its own uploads' outcome, never
their content, and the reason code names a rule, not a value.
"""

# no `from __future__ import annotations`: FastAPI reads the endpoints' annotations,
# which name the closure's dependency (DeviceDep)
import logging
import secrets
import threading
import time
from collections import defaultdict, deque
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from pathlib import PurePosixPath
from typing import Annotated

from fastapi import Depends, FastAPI, Header, HTTPException, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field

from flows.upload_service.incoming import Refused, part_layout
from flows.upload_service.ingestion import ingest_upload_id, open_incoming, open_registry
from flows.upload_service.registry import Device
from pipeline.settings import Settings

log = logging.getLogger("flows.upload_service")

SUFFIXES = (".zip", ".txt")  # one file per upload: a zipped export, or a GnssLogger log


class StartUpload(BaseModel):
    size: int = Field(..., ge=1, description="bytes of the upload")
    filename: str = Field(
        ..., max_length=255, description="only its suffix is kept: .zip (an export) or .txt"
    )


class PartOut(BaseModel):
    part_number: int
    offset: int
    length: int
    url: str


class Started(BaseModel):
    upload_id: str
    expires_at: float = Field(..., description="Unix seconds: every part must arrive before")
    part_size: int
    parts: list[PartOut]


class UploadStatus(BaseModel):
    upload_id: str
    status: str = Field(..., description="pending | ingested | duplicate | quarantined | rejected")
    reason_code: str | None = None
    trajectories: int = 0
    parts_received: list[int] | None = Field(
        None, description="while not completed: the parts that arrived (send the others)"
    )


class RequestLimiter:
    """A sliding one-minute window of each device's requests (in this process)."""

    def __init__(self, per_minute: int):
        self.per_minute = per_minute
        self.seen: dict[str, deque] = defaultdict(deque)
        self.lock = threading.Lock()

    def check(self, device_id: str) -> None:
        now = time.monotonic()
        with self.lock:
            q = self.seen[device_id]
            while q and q[0] < now - 60:
                q.popleft()
            if len(q) >= self.per_minute:
                retry = int(q[0] + 60 - now) + 1
                raise HTTPException(
                    429,
                    f"over {self.per_minute} requests a minute",
                    headers={"Retry-After": str(retry)},
                )
            q.append(now)


def create_app(settings: Settings) -> FastAPI:
    registry = open_registry(settings)
    incoming = open_incoming(settings)
    if incoming.store.local_path is not None:
        incoming.store.local_path.mkdir(parents=True, exist_ok=True)
    u = settings.uploads
    limiter = RequestLimiter(u.requests_per_minute)
    ingestion = ThreadPoolExecutor(max_workers=1, thread_name_prefix="dvse-ingest")

    @asynccontextmanager
    async def lifespan(_app):
        yield
        ingestion.shutdown(wait=True, cancel_futures=True)  # the scan takes the rest

    app = FastAPI(
        title="DVSE upload service",
        version="1",
        description=__doc__.split("\n\n", 1)[0],
        lifespan=lifespan,
    )
    app.state.ingestion = ingestion

    @app.exception_handler(Refused)
    async def refused(_request, exc: Refused):
        return JSONResponse({"detail": str(exc), "code": exc.code}, status_code=exc.status)

    def device(authorization: str | None = Header(None)) -> Device:
        scheme, _, token = (authorization or "").partition(" ")
        dev = registry.device_of_token(token.strip()) if scheme.lower() == "bearer" else None
        if dev is None:
            raise HTTPException(
                401,
                "a valid device token is needed (Authorization: Bearer <token>)",
                headers={"WWW-Authenticate": "Bearer"},
            )
        limiter.check(dev.device_id)
        return dev

    DeviceDep = Annotated[Device, Depends(device)]

    def own(upload_id: str, dev: Device):
        rec = registry.upload(upload_id)
        if rec is None or rec.device_id != dev.device_id:
            raise HTTPException(404, "no such upload")
        return rec

    def trigger(upload_id: str) -> None:
        if u.trigger == "inline":
            ingestion.submit(_ingest_logged, upload_id, settings)
        elif u.trigger == "deployment":
            threading.Thread(target=_run_deployment, args=(upload_id,), daemon=True).start()

    @app.get("/healthz", include_in_schema=False)
    def healthz() -> dict:
        return {"ok": True}

    @app.post("/v1/uploads", status_code=201, response_model=Started)
    def start(body: StartUpload, dev: DeviceDep) -> Started:
        suffix = PurePosixPath(body.filename).suffix.lower()
        if suffix not in SUFFIXES:
            raise HTTPException(
                422, f"filename: a {' or '.join(SUFFIXES)} file expected (a zipped export)"
            )
        cap_mb = dev.max_megabytes or u.max_megabytes
        if body.size > cap_mb * 1e6:
            raise HTTPException(413, f"size: {body.size} bytes, at most {cap_mb:g} MB")
        per_hour = dev.uploads_per_hour or u.uploads_per_hour
        now = time.time()
        recent = registry.uploads_since(dev.device_id, now - 3600)
        if len(recent) >= per_hour:
            retry = int(recent[-per_hour] + 3600 - now) + 1
            raise HTTPException(
                429, f"over {per_hour} uploads an hour", headers={"Retry-After": str(retry)}
            )
        upload_id = secrets.token_hex(16)
        part_size = int(u.part_megabytes * (1 << 20))
        expires_at = now + u.url_expiry_s
        multipart_id, parts = incoming.start(upload_id, body.size, part_size, expires_at)
        registry.add_upload(
            upload_id=upload_id,
            device_id=dev.device_id,
            created_at=now,
            expires_at=expires_at,
            size=body.size,
            suffix=suffix,
            part_size=part_size,
            multipart_id=multipart_id,
        )
        return Started(
            upload_id=upload_id,
            expires_at=expires_at,
            part_size=part_size,
            parts=[
                PartOut(part_number=p.number, offset=p.offset, length=p.length, url=p.url)
                for p in parts
            ],
        )

    @app.get("/v1/uploads/{upload_id}", response_model=UploadStatus)
    def status(upload_id: str, dev: DeviceDep) -> UploadStatus:
        rec = own(upload_id, dev)
        received = None
        if rec.open:
            received = sorted(incoming.received(upload_id, rec.multipart_id))
        return UploadStatus(
            upload_id=upload_id,
            status=rec.public_status,
            reason_code=rec.reason_code,
            trajectories=rec.n_trajectories or 0,
            parts_received=received,
        )

    @app.post("/v1/uploads/{upload_id}/complete", response_model=UploadStatus)
    def complete(upload_id: str, dev: DeviceDep):
        rec = own(upload_id, dev)
        if rec.open and registry.claim_completion(upload_id):  # one call joins the parts
            try:
                etag = incoming.complete(rec)
            except Refused as exc:
                if exc.status in (403, 413):  # the parts are gone: this upload is over
                    registry.reject(upload_id, exc.code)
                else:  # a part still to send: the phone sends it and completes again
                    registry.release_completion(upload_id)
                raise
            except BaseException:
                registry.release_completion(upload_id)
                raise
            if registry.complete(upload_id, etag):
                trigger(upload_id)
        rec = registry.upload(upload_id)
        body = UploadStatus(
            upload_id=upload_id,
            status=rec.public_status,
            reason_code=rec.reason_code,
            trajectories=rec.n_trajectories or 0,
        )
        return JSONResponse(body.model_dump(), status_code=202 if body.status == "pending" else 200)

    @app.put("/v1/uploads/{upload_id}/parts/{number}", include_in_schema=False)
    async def put_part(
        upload_id: str,
        number: int,
        request: Request,
        expires: int = Query(...),
        signature: str = Query(...),
    ):
        """A part's bytes, on a local store (the service's own signed part URL)."""
        if incoming.store.remote:
            raise HTTPException(404, "parts go to the object store's URLs")
        incoming.check_url(upload_id, number, expires, signature)
        rec = await run_in_threadpool(registry.upload, upload_id)
        layout = {n: ln for n, _, ln in part_layout(rec.size, rec.part_size)} if rec else {}
        if rec is None or rec.state != "created" or number not in layout:
            raise HTTPException(404, "no such upload part (completed already?)")
        declared = request.headers.get("content-length")
        if declared and declared.isdigit() and int(declared) > layout[number]:
            raise Refused(413, "too_large", f"part {number} is over its {layout[number]} bytes")
        # file writes and the fsync off the event loop: other requests go on meanwhile
        writer = await run_in_threadpool(incoming.part_writer, upload_id, number, layout[number])
        try:
            async for chunk in request.stream():
                await run_in_threadpool(writer.write, chunk)
        except Refused:
            raise
        except BaseException:
            writer.discard()
            raise
        await run_in_threadpool(writer.commit)
        return {"part_number": number, "size": layout[number]}

    return app


def _ingest_logged(upload_id: str, settings: Settings) -> None:
    try:
        row = ingest_upload_id(upload_id, settings)
        log.info("upload %s: %s", upload_id, row["status"])
    except Exception:  # the scheduled ingest retries it; the service stays up
        log.exception("upload %s: ingestion failed (the scheduled ingest retries it)", upload_id)


def _run_deployment(upload_id: str) -> None:
    try:
        from prefect.deployments import run_deployment

        run_deployment("ingest/ingest", parameters={"uploads": [upload_id]}, timeout=0)
    except Exception:
        log.exception(
            "upload %s: cannot start the ingest deployment (the schedule catches it)", upload_id
        )


class Running:
    """The service on ``host:port`` in a thread of this process, for as long as the
    ``with`` block runs (the tests' and the load test's service; `dvse api` for real)."""

    def __init__(self, settings: Settings, host: str = "127.0.0.1", port: int = 8000):
        import uvicorn

        self.app = create_app(settings)
        config = uvicorn.Config(self.app, host=host, port=port, log_level="warning")
        self.server = uvicorn.Server(config)
        self.url = f"http://{host}:{port}"
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> "Running":
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the upload service did not start on {self.url}")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)
        self.app.state.ingestion.shutdown(wait=True, cancel_futures=True)

    def drain(self, timeout: float = 300.0) -> None:
        """Wait until every ingestion the service started (trigger inline) is done."""
        done = self.app.state.ingestion.submit(lambda: None)
        done.result(timeout=timeout)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
