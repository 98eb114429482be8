"""``dvse drivers``: what the platform holds of a driver, and its erasure on request."""

from __future__ import annotations

import json

import click

from flows.cli.options import CONTEXT, State, json_option
from flows.cli.render import print_records


def _pseudonym(state: State, pseudonym: str | None, account: str | None) -> str:
    if (pseudonym is None) == (account is None):
        raise click.UsageError("give the driver's PSEUDONYM or --account ID, one of them")
    if account is None:
        return pseudonym
    from pipeline.anonymize import pseudonym as make

    return make(state.existing().secret_bytes(), "driver", account)


@click.group(context_settings=CONTEXT)
def drivers() -> None:
    """A driver's data by pseudonym (the handle for a request about it): what the lake
    holds, and its erasure."""


@drivers.command("show", context_settings=CONTEXT)
@click.argument("pseudonym", required=False)
@click.option("--account", default=None, help="The driver's account id instead (never stored).")
@json_option
@click.pass_obj
def show(state: State, pseudonym: str | None, account: str | None, as_json: bool) -> None:
    """The rows each lake table holds of the driver's uploads and trajectories."""
    name = _pseudonym(state, pseudonym, account)
    lake = state.existing().open_lake().init()
    hashes = lake.driver_uploads(name)
    tids, counts = lake.upload_rows(hashes)
    out = {"trajectories": len(tids), "uploads": len(hashes), "rows": counts}
    if as_json:
        click.echo(json.dumps(out, indent=2))
        return
    print_records(
        f"driver {name}: {len(hashes)} uploads, {len(tids)} trajectories",
        [{"table": t, "rows": n} for t, n in counts.items()],
    )


@drivers.command("erase", context_settings=CONTEXT)
@click.argument("pseudonym", required=False)
@click.option("--account", default=None, help="The driver's account id instead (never stored).")
@click.option("--yes", is_flag=True, help="Do not ask for confirmation.")
@click.option(
    "--no-vacuum",
    is_flag=True,
    help="Leave the replaced files to the next `dvse lake vacuum` (time travel reads them "
    "until then).",
)
@json_option
@click.pass_obj
def erase(
    state: State,
    pseudonym: str | None,
    account: str | None,
    yes: bool,
    no_vacuum: bool,
    as_json: bool,
) -> None:
    """Erase a driver (GDPR Art. 17): every row of its uploads and trajectories in every
    lake table (uploads, trajectories, imu, gnss, tracks, quarantine, splits,
    window_errors), its dataset shards, the quarantine's copies of its uploads (those
    its devices sent through the upload service too), and (unless --no-vacuum) the old
    Parquet files, so that the bytes are gone. An audit record that names no one goes
    to <workdir>/erasures/. Aggregate results (the results table, MLflow metrics) stay.
    Should the driver send the same recording again, it is ingested anew."""
    from flows.decisions import erase_driver

    name = _pseudonym(state, pseudonym, account)
    settings = state.existing()
    if not yes:
        click.confirm(f"erase every row of driver {name}?", abort=True)
    record = erase_driver(settings, name, vacuum=not no_vacuum)
    if as_json:
        click.echo(json.dumps(record, indent=2))
        return
    print_records(
        f"erasure {record['erasure_id']}",
        [
            {
                "table": t,
                "rows removed": n,
                "rows left": record["rows_left"][t],
                "files deleted": record["files_deleted"].get(t, 0),
            }
            for t, n in record["rows_removed"].items()
        ],
    )
    click.echo(
        f"{record['uploads']} uploads, {record['trajectories']} trajectories; "
        f"{record['dataset_shards_removed']} dataset shards and "
        f"{record['quarantined_copies_removed']} quarantined copies removed"
    )
