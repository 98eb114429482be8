"""``dvse uploads`` (list, show, re-flag, remove an upload) and ``dvse quarantine`` (list
it, re-read it with today's readers): ingestion decisions changed after the fact
(flows/decisions.py)."""

from __future__ import annotations

import json

import click

from flows.cli.options import CONTEXT, State, json_option
from flows.cli.render import json_values, print_records

STATUSES = ("ingested", "duplicate", "quarantined")


def _flags(row: dict) -> str:
    named = ("evaluation_only", "training_only", "simulated")
    return ",".join(n.replace("_", "-") for n in named if row[n])


@click.group("uploads", context_settings=CONTEXT)
def uploads() -> None:
    """The uploads the lake's manifest holds, by hash (a prefix of 6+ hex digits will do):
    list them, show one, change its flags, remove it."""


@uploads.command("list", context_settings=CONTEXT)
@click.option("--status", type=click.Choice(STATUSES), default=None, help="Only these.")
@json_option
@click.pass_obj
def list_cmd(state: State, status: str | None, as_json: bool) -> None:
    """Every upload: hash, day, status, format, trajectories, seconds, the reason code of
    a quarantine, and its trajectories' flags."""
    from flows.decisions import list_uploads

    rows = list_uploads(state.existing(), status)
    if as_json:
        click.echo(json.dumps(json_values(rows), indent=2))
        return

    shown = [
        {
            "upload": r["upload_hash"][:12],
            "day": r["day"],
            "status": r["status"],
            "format": r["source_format"],
            "trajectories": r["n_trajectories"],
            "seconds": r["n_seconds"],
            "reason": r["reason_code"],
            "flags": _flags(r),
        }
        for r in rows
    ]
    print_records(f"{len(rows)} uploads (--json: every column, whole hashes)", shown)


@uploads.command("show", context_settings=CONTEXT)
@click.argument("upload")
@json_option
@click.pass_obj
def show(state: State, upload: str, as_json: bool) -> None:
    """One upload: its manifest row, its trajectories with their flags and their windows
    in the latest split, its quarantine reason, the device that sent it (upload service),
    and the rows each lake table holds of it."""
    from flows.decisions import show_upload

    out = show_upload(state.existing(), upload)
    if as_json:
        click.echo(json.dumps(json_values(out), indent=2, default=str))
        return
    u = out["upload"]
    click.echo(f"upload {u['upload_hash']}")
    for key in ("day", "status", "source_format", "n_trajectories", "n_seconds", "reader_version"):
        click.echo(f"  {key:<16}{u[key]}")
    if u.get("reason"):
        click.echo(f"  {'reason':<16}{u['reason_code']}: {u['reason']}")
    if out["device"]:
        click.echo(f"  {'device':<16}{out['device']}")
    if out["quarantine"]:
        click.echo(f"  {'quarantined':<16}{out['quarantine']['original']} (copy kept)")
    split = (out["latest_split"] or "none")[:16]
    shown = [
        {
            "trajectory": t["trajectory_id"][:12],
            "segment": t["segment_index"],
            "seconds": t["n_seconds"],
            "labelled": t["n_labeled"],
            "flags": _flags(t),
            "train": t["train_windows"],
            "val": t["val_windows"],
            "test": t["test_windows"],
        }
        for t in out["trajectories"]
    ]
    print_records(f"trajectories, and their windows in the latest split {split}", shown)
    print_records("rows per table", [{"table": t, "rows": n} for t, n in out["rows"].items()])


@uploads.command("set", context_settings=CONTEXT)
@click.argument("upload")
@click.option(
    "--evaluation-only", "flag", flag_value="evaluation_only", help="Never train or validate on it."
)
@click.option(
    "--training-only", "flag", flag_value="training_only", help="Always in train, never scored."
)
@click.option("--neither", "flag", flag_value="neither", help="Split like any drive.")
@click.option(
    "--published",
    "flag",
    flag_value="published",
    help="Not changeable here: the privacy zones were cut at ingestion (remove the upload "
    "and ingest it again with --published).",
)
@json_option
@click.pass_obj
def set_cmd(state: State, upload: str, flag: str | None, as_json: bool) -> None:
    """Change an ingested upload's flags, and say what that changes in a split made now
    (of the latest split's kind and seed). Stored splits stay as they are (runs trained
    on them stay reproducible): `dvse splits` makes the new one training then uses."""
    from flows.decisions import set_flags
    from pipeline.errors import BadValue

    if flag is None:
        raise click.UsageError("give one of --evaluation-only, --training-only, --neither")
    if flag == "published":
        raise BadValue(
            "--published: the privacy zones were cut when the upload was ingested, and only "
            "its rows were kept; `dvse uploads remove` it and ingest the file again with "
            "--published"
        )
    out = set_flags(state.existing(), upload, flag == "evaluation_only", flag == "training_only")
    if as_json:
        click.echo(json.dumps(out, indent=2))
        return
    s = out["split"]
    click.echo(
        f"upload {out['upload_hash'][:12]}: {out['trajectories_changed']} trajectories "
        f"re-flagged ({flag.replace('_', '-')})"
    )

    def windows(d: dict) -> str:
        return ", ".join(f"{n} {k}" for k, n in sorted(d.items())) or "none (evaluation only)"

    click.echo(
        f"in a {s['kind']} split of seed {s['seed']} made now, its windows: "
        f"{windows(s['upload_windows_before'])} -> {windows(s['upload_windows_after'])}; "
        f"{s['other_windows_moved']} windows of other drives change split"
    )
    click.echo("the stored splits stay; run `dvse splits` to make the new one the latest")


@uploads.command("remove", context_settings=CONTEXT)
@click.argument("upload")
@click.option("--yes", is_flag=True, help="Do not ask for confirmation.")
@click.option(
    "--vacuum", is_flag=True, help="Delete the replaced files now (time travel ends there)."
)
@json_option
@click.pass_obj
def remove(state: State, upload: str, yes: bool, vacuum: bool, as_json: bool) -> None:
    """Remove an upload (any status) from the lake: its rows in every table, its
    trajectories' splits and window errors, its dataset shards and its quarantined copy.
    The same file can be ingested again afterwards (with other flags, say)."""
    from flows.decisions import remove_upload

    if not yes:
        click.confirm(f"remove upload {upload} and every row of it?", abort=True)
    out = remove_upload(state.existing(), upload, vacuum)
    if as_json:
        click.echo(json.dumps(out, indent=2))
        return
    print_records(
        f"upload {out['upload_hash'][:12]} removed ({out['trajectories']} trajectories)",
        [
            {"table": t, "rows removed": n, "rows left": out["rows_left"][t]}
            for t, n in out["rows_removed"].items()
        ],
    )


@click.group(context_settings=CONTEXT)
def quarantine() -> None:
    """The uploads that could not land, with their original bytes and reason: list them,
    re-read them once a reader is fixed."""


@quarantine.command("list", context_settings=CONTEXT)
@click.option("--reason", default=None, help="Only this reason code.")
@json_option
@click.pass_obj
def quarantine_list(state: State, reason: str | None, as_json: bool) -> None:
    """The quarantined uploads and their reason codes."""
    from flows.decisions import quarantined

    rows = [{"upload_hash": h, "reason_code": c} for h, c in quarantined(state.existing(), reason)]
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    print_records(f"{len(rows)} quarantined", rows)


@quarantine.command("retry", context_settings=CONTEXT)
@click.option("--reason", default=None, help="Only the uploads of this reason code.")
@click.option("--evaluation-only", is_flag=True, help="As `dvse ingest --evaluation-only`.")
@click.option("--training-only", is_flag=True, help="As `dvse ingest --training-only`.")
@click.option("--published", is_flag=True, help="As `dvse ingest --published`.")
@json_option
@click.pass_obj
def retry(
    state: State,
    reason: str | None,
    evaluation_only: bool,
    training_only: bool,
    published: bool,
    as_json: bool,
) -> None:
    """Re-read the quarantined uploads (of one reason code, or all) with today's readers:
    one that lands now leaves the quarantine; one refused again stays with its new
    reason. The flags apply to every upload retried (a quarantine keeps none); the
    sender of an upload that came through the upload service is kept."""
    from flows.decisions import retry_quarantine
    from pipeline.errors import BadValue

    if evaluation_only and training_only:
        raise BadValue("an upload is evaluation-only or training-only, not both")
    done = retry_quarantine(state.existing(), reason, evaluation_only, training_only, published)
    rows = [
        {
            "upload_hash": r.upload_hash[:12] if not as_json else r.upload_hash,
            "was": r.was,
            "now": r.result.status if r.result else "kept",
            "reason_code": (r.result.reason_code if r.result else None) or "",
            "trajectories": r.result.n_trajectories if r.result else 0,
            "note": r.why or (r.result.reason or "" if r.result else "")[:80],
        }
        for r in done
    ]
    if as_json:
        click.echo(json.dumps(rows, indent=2))
        return
    landed = sum(r["now"] == "ingested" for r in rows)
    print_records(f"{len(rows)} retried, {landed} ingested now", rows)
