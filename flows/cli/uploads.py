"""``dvse api`` (the upload service) and ``dvse devices`` (the phones allowed to use it)."""

from __future__ import annotations

import json
import secrets

import click

from flows.cli.options import CONTEXT, State, json_option
from flows.cli.render import print_records


@click.command("api", context_settings=CONTEXT)
@click.option("--host", default="127.0.0.1", show_default=True, help="Address to listen on.")
@click.option("--port", default=8000, show_default=True, type=int, help="Port to listen on.")
@click.pass_obj
def api(state: State, host: str, port: int) -> None:
    """Run the upload service: phones start an upload, PUT its parts to the URLs they get
    (the object store's presigned URLs, or this service on a local store), complete it,
    and poll its status; OpenAPI docs at /docs. Each completed upload is ingested as the
    setting `uploads.trigger` says (inline: here, one at a time). Runs until interrupted.

    The URLs it hands out start with `uploads.public_url` (local store) or
    `uploads.public_s3_url`: set them to what the phones can reach.
    """
    import uvicorn

    from flows.environment import prefect_environment
    from flows.upload_service.app import create_app

    settings = state.settings()
    if settings.uploads.public_url is None:  # phones reach it where it listens
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        uploads = settings.uploads.model_copy(update={"public_url": f"http://{shown}:{port}"})
        settings = settings.model_copy(update={"uploads": uploads})
    settings.workspace.ensure()  # it takes uploads: makes a workspace on purpose, as ingest
    prefect_environment(settings)
    app = create_app(settings)
    click.echo(
        f"upload service on http://{host}:{port} (docs: /docs); incoming: "
        f"{settings.incoming_store()}; trigger: {settings.uploads.trigger}"
    )
    uvicorn.run(app, host=host, port=port, log_level="info", workers=1)


@click.group(context_settings=CONTEXT)
def devices() -> None:
    """The devices allowed to upload: each has one token (shown once, stored hashed),
    mapped to its driver's pseudonym; revoking it refuses its next request."""


@devices.command("add", context_settings=CONTEXT)
@click.option(
    "--driver",
    required=True,
    help="The driver's account id: only its pseudonym is stored (the id itself nowhere).",
)
@click.option("--label", default=None, help="A note for operators (not personal data).")
@click.option(
    "--max-mb", type=float, default=None, help="Size limit [default: uploads.max_megabytes]."
)
@click.option(
    "--per-hour", type=int, default=None, help="Uploads an hour [default: uploads.uploads_per_hour]"
)
@json_option
@click.pass_obj
def add(state: State, driver: str, label, max_mb, per_hour, as_json: bool) -> None:
    """Register a device; prints its id and its token (the only time it is shown)."""
    from flows.upload_service.ingestion import open_registry
    from pipeline.anonymize import pseudonym

    settings = state.existing()
    secret = settings.secret_bytes()
    device_id = f"dev-{secrets.token_hex(6)}"
    token = open_registry(settings).add_device(
        pseudonym(secret, "driver", driver),
        pseudonym(secret, "device", device_id),
        device_id,
        label,
        max_mb,
        per_hour,
    )
    if as_json:
        click.echo(json.dumps({"device_id": device_id, "token": token}))
        return
    click.echo(f"device {device_id}\ntoken  {token}\n(keep the token: it is not shown again)")


@devices.command("revoke", context_settings=CONTEXT)
@click.argument("device_id")
@click.pass_obj
def revoke(state: State, device_id: str) -> None:
    """Revoke a device's token: its next request is refused (401)."""
    from flows.upload_service.ingestion import open_registry

    if not open_registry(state.existing()).revoke(device_id):
        raise click.ClickException(f"{device_id}: no such device, or revoked already")
    click.echo(f"revoked {device_id}")


@devices.command("list", context_settings=CONTEXT)
@json_option
@click.pass_obj
def list_devices(state: State, as_json: bool) -> None:
    """Every device: id, label, driver pseudonym, created, revoked, uploads."""
    from flows.upload_service.ingestion import open_registry

    rows = open_registry(state.existing()).devices()
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    print_records("devices", rows)
