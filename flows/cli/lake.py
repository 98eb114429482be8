"""``dvse lake``: the lake's tables, kept fast and small (optimize, vacuum), and the old
layout converted (migrate)."""

from __future__ import annotations

import json

import click

from flows.cli.options import CONTEXT, State, json_option, progress, quiet_option
from flows.cli.render import print_records
from pipeline.constants import LAKE_TABLES as TABLES


@click.group(context_settings=CONTEXT)
def lake() -> None:
    """The lake's Delta tables: status, optimize, vacuum, migrate (docs/lake.md).

    The lake is `lake.uri` of the settings: a folder (default <workdir>/lake) or
    s3://bucket/prefix on any S3-compatible server (`lake.s3.*`).
    """


tables_option = click.option(
    "--table",
    "tables",
    multiple=True,
    type=click.Choice(TABLES),
    help="Only this table (repeatable) [default: every table].",
)


@lake.command("status", context_settings=CONTEXT)
@json_option
@click.pass_obj
def status(state: State, as_json: bool) -> None:
    """Each table's Delta version, files, rows and size, its last operation, and the
    uploads whose rows the catalog does not show: waiting for their manifest (an
    ingestion in flight, or killed: the next ingest of the upload completes it), or of a
    duplicate or quarantined upload (optimize removes them)."""
    settings = state.of_lake()
    lk = settings.open_lake().init()
    tables = lk.describe()
    stray = lk.stray_rows()
    if as_json:
        click.echo(json.dumps({"lake": lk.uri, "tables": tables, **stray}, indent=2))
        return
    print_records(f"lake {lk.uri}", tables)
    why = {
        "waiting": "without a manifest row (an ingestion in flight or interrupted; "
        "ingesting the upload again completes it)",
        "not_ingested": "whose manifest says duplicate or quarantined (a run killed before "
        "removing them; `dvse lake optimize` removes them)",
    }
    for kind, by_table in stray.items():
        for table, hashes in by_table.items():
            click.echo(
                f"{table}: rows of {len(hashes)} upload(s) {why[kind]}: "
                + ", ".join(h[:12] for h in hashes[:5])
                + (" ..." if len(hashes) > 5 else "")
            )


@lake.command("optimize", context_settings=CONTEXT)
@tables_option
@click.option(
    "--target-mb",
    type=click.FloatRange(min=1),
    default=128.0,
    show_default=True,
    help="Size of the files compaction writes.",
)
@json_option
@click.pass_obj
def optimize(state: State, tables: tuple[str, ...], target_mb: float, as_json: bool) -> None:
    """Compact each table's small files (one per ingest batch) into few large ones,
    each compacted file sorted by what readers filter on (imu and gnss by upload and
    trajectory, splits by digest, window_errors by run), so that a reader of one skips
    the rest. Files of half the target size or more stay as they are. First removes the
    rows a killed run left of duplicate or quarantined uploads. Safe while ingestion
    runs; the nightly flow runs it too."""
    lk = state.of_lake().open_lake().init()
    reports = lk.optimize(tables or TABLES, target_mb)
    if as_json:
        click.echo(json.dumps(reports, indent=2))
        return
    print_records(f"optimize {lk.uri}", reports)


@lake.command("vacuum", context_settings=CONTEXT)
@tables_option
@click.option(
    "--retention-hours",
    type=click.IntRange(min=0),
    default=None,
    help="Keep the files of the last N hours: time travel reaches that far back "
    "[settings: lake.retention_hours, 168].",
)
@click.option("--dry-run", is_flag=True, help="List what would be deleted; delete nothing.")
@json_option
@click.pass_obj
def vacuum(
    state: State, tables: tuple[str, ...], retention_hours: int | None, dry_run: bool, as_json: bool
) -> None:
    """Delete data files no table version of the retention period reads (those that
    optimize replaced, or that a commit which lost a race wrote). Versions older than the
    retention can no longer be read (`Lake.at`, a split's lake_versions). The nightly flow
    runs it after optimize."""
    settings = state.of_lake()
    lk = settings.open_lake().init()
    hours = settings.lake.retention_hours if retention_hours is None else retention_hours
    reports = lk.vacuum(hours, dry_run, tables or TABLES)
    if as_json:
        click.echo(json.dumps(reports, indent=2))
        return
    print_records(f"vacuum {lk.uri} (retention {hours} h)", reports)


@lake.command("migrate", context_settings=CONTEXT)
@click.option(
    "--remove-old",
    is_flag=True,
    help="Delete lake/_v1/ (the old files) once every table is checked equal.",
)
@json_option
@quiet_option
@click.pass_obj
def migrate(state: State, remove_old: bool, as_json: bool, quiet: bool) -> None:
    """Convert a lake of the old layout (a Parquet file per upload and table, before
    2026-12-17) to Delta tables, in place: the old files move to lake/_v1/, every row
    they held is appended once, and each table is checked against them (row count and
    content hash). Safe to interrupt and to run again; nothing is deleted unless
    --remove-old. The workspace's per-window errors of older runs
    (runs/*/windows-*.parquet) go to the window_errors table."""
    from model.runs import import_legacy_window_errors
    from pipeline.errors import DvseError
    from pipeline.lake_migrate import migrate as run_migration

    settings = state.of_lake()
    store = settings.lake_store()
    if store.local_path is None:
        raise DvseError(f"{store.uri}: only a local lake can be of the old layout")
    with progress("migrating", quiet or as_json, "{task.fields[name]}") as bar:
        task = bar.add_task("migrate", total=None, name="")
        report = run_migration(
            store.local_path,
            on_file=lambda name: bar.update(task, advance=1, name=name[-50:]),
            remove_old=remove_old,
        )
    imported = 0
    if report.ok:
        imported = import_legacy_window_errors(settings.open_lake(), settings.workspace.runs)
    if as_json:
        click.echo(json.dumps({**report.to_dict(), "window_errors_imported": imported}, indent=2))
    else:
        rows = [
            {
                "table": t.table,
                "old files": t.files,
                "left out": t.left_out,
                "rows old": t.rows_old,
                "rows new": t.rows_new,
                "hash old": t.hash_old[:16],
                "hash new": t.hash_new[:16],
                "equal": "yes" if t.equal else "NO",
            }
            for t in report.tables
        ]
        title = f"migrate {report.lake}" + (" (migrated before)" if report.already else "")
        print_records(title, rows)
        if imported:
            click.echo(f"window_errors: {imported} evaluation(s) of older runs imported")
        if report.ok and not remove_old:
            click.echo(
                f"the old files stay in {report.lake}/_v1/: delete it (--remove-old) once sure"
            )
    if not report.ok:
        raise DvseError(
            "migration: a table differs from the old files (see the table); nothing was deleted"
        )
