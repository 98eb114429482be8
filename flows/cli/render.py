"""What the commands print: Rich tables for people, JSON or CSV for scripts."""

from __future__ import annotations

import json
from pathlib import Path

import click


def print_simulation(summary, out: Path, as_json: bool) -> None:
    from rich.console import Console
    from rich.table import Table

    written = summary.written
    data = {
        "out": str(out),
        "uploads": len(summary.trips),
        "written": len(written),
        "skipped_existing": len(summary.trips) - len(written),
        "drivers": len(summary.counts("driver_id")),
        "devices": len(summary.counts("device_id")),
        "hours": round(summary.hours, 3),
        "bytes": summary.bytes,
        "wall_s": round(summary.wall_s, 2),
        "formats": dict(summary.counts("format")),
        "device_models": dict(summary.counts("device_model")),
        "placements": dict(summary.counts("placement")),
        "imu_rates_hz": {f"{k:g}": v for k, v in summary.counts("imu_rate_hz").items()},
        "gnss_outages": sum(t.gnss_outages for t in summary.trips),
        "handling_events": sum(t.handling_events for t in summary.trips),
    }
    if as_json:
        click.echo(json.dumps(data, indent=2))
        return
    table = Table(title=f"Simulated fleet → {out}", show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    for key in (
        "uploads",
        "written",
        "skipped_existing",
        "drivers",
        "devices",
        "hours",
        "gnss_outages",
        "handling_events",
    ):
        table.add_row(key.replace("_", " "), str(data[key]))
    table.add_row("bytes", f"{data['bytes'] / 1e6:.1f} MB")
    rate = summary.hours / summary.wall_s if summary.wall_s > 0 and written else 0.0
    table.add_row("wall time", f"{data['wall_s']:.1f} s ({rate:.2f} simulated h/s)")
    for key in ("formats", "device_models", "placements", "imu_rates_hz"):
        table.add_row(
            key.replace("_", " "), ", ".join(f"{k}: {v}" for k, v in sorted(data[key].items()))
        )
    Console().print(table)


def print_ingest(results, as_json: bool, stale=()) -> None:
    """The ingestion table (or JSON); ``stale``: pipeline.formats.StaleReader rows of
    the lake, warned of on stderr already, listed in the JSON."""
    from collections import Counter

    from rich.console import Console
    from rich.table import Table

    from pipeline.errors import printable

    counts = Counter(r.status for r in results)
    rows = [
        {
            "upload": printable(r.path.name),
            "upload_hash": r.upload_hash,  # what `dvse uploads show|set|remove` take
            "status": r.status,
            "format": r.source_format,
            "trajectories": r.n_trajectories,
            "seconds": r.n_seconds,
            "reason_code": r.reason_code,
            "reason": printable(r.reason.splitlines()[0]) if r.reason else None,
            "dropped": dict(r.dropped),
        }
        for r in results
    ]
    if as_json:
        out = {"counts": dict(counts), "uploads": rows}
        out["stale_readers"] = [s._asdict() for s in stale]
        click.echo(json.dumps(out, indent=2))
        return
    table = Table(
        title=f"Ingestion: {counts.get('ingested', 0)} ingested, "
        f"{counts.get('duplicate', 0)} duplicate, "
        f"{counts.get('quarantined', 0)} quarantined"
        + (f", {counts['waiting']} still being written" if counts.get("waiting") else "")
        + (f", {counts['failed']} failed" if counts.get("failed") else "")
        + (f", {counts['skipped']} skipped (not uploads)" if counts.get("skipped") else ""),
        title_justify="left",
    )
    for col in ("upload", "status", "format", "trajectories", "seconds", "reason / dropped"):
        table.add_column(col, overflow="fold")
    style = {
        "ingested": "green",
        "duplicate": "dim",
        "quarantined": "red",
        "waiting": "yellow",
        "failed": "bold red",
    }
    for r in rows:
        note = (
            f"{r['reason_code']}: {r['reason']}"
            if r["reason_code"]
            else r["reason"] or ", ".join(f"{k} ({v})" for k, v in r["dropped"].items())
        )
        table.add_row(
            r["upload"],
            f"[{style[r['status']]}]{r['status']}",
            r["format"] or "?",
            str(r["trajectories"]),
            str(r["seconds"]),
            note,
        )
    Console().print(table)


def print_results(run: str, results: dict) -> None:
    """One table per reference speed: the model, constant_speed and the true pose side by
    side, 95 % intervals over trajectories in brackets."""
    from rich.console import Console
    from rich.table import Table

    from model.evaluate import result_columns

    console = Console()
    cols = result_columns(results)
    for ref in ("gnss", "truth"):
        mine = [(label, ms) for label, prefix, ms in cols if prefix.endswith(ref)]
        if not mine:
            continue
        table = Table(title=f"run {run}, data {results['selection']}, against {ref}")
        table.title_justify = "left"
        table.add_column("metric")
        for label, _ in mine:
            table.add_column(label, justify="right")
        for h in results["protocol"]["horizons"]:
            for m, unit, ci in (
                ("vel_mae", "m/s", True),
                ("vel_p80", "m/s", False),
                ("dist_mae", "m", True),
                ("dist_p80", "m", False),
                ("skill", "", True),
                ("windows", "", False),
                ("trajectories", "", False),
            ):
                key = f"{m}_{h}s"
                table.add_row(f"{key} {unit}".strip(), *(_cell(ms, key, ci) for _, ms in mine))
        console.print(table)
    p = results["protocol"]
    skipped = ", ".join(
        f"{h} s: {p[f'no_fix_{h}s']} windows without a fix at the start, "
        f"{p[f'short_trajectories_{h}s']} trajectories too short"
        for h in p["horizons"]
    )
    console.print(
        f"context {p['min_context_s']}-{p['max_context_s']} s before each outage; "
        f"skipped: {skipped}"
    )


def _cell(ms: dict, key: str, ci: bool) -> str:
    import numpy as np

    if key not in ms:
        return "n/a"
    digits = 0 if key.startswith(("windows", "trajectories", "dist")) else 2
    text = f"{ms[key]:.{digits}f}"
    if ci and np.isfinite(ms.get(f"{key}_lo95", np.nan)):
        text += f" [{ms[f'{key}_lo95']:.{digits}f}, {ms[f'{key}_hi95']:.{digits}f}]"
    return text


def print_table(cols: list[str], rows: list, limit: int = 50, title: str | None = None) -> None:
    """Rows as a table as wide as the terminal (at least 100 columns): a value or a column
    name that does not fit wraps, never cut; where the table is wider than that, a hint
    (on stderr) names the formats that keep every value on one line."""
    from rich.console import Console
    from rich.table import Column, Table

    # a title left-aligned on one line, however narrow the table (rich would wrap it
    # to the table's width)
    table = Table(
        *(Column(c, overflow="fold") for c in cols),
        title=title,
        title_justify="left",
        min_width=min(len(title or ""), 100),
    )
    for r in rows[:limit]:
        table.add_row(*("" if v is None else str(v) for v in r))
    console = Console(width=max(100, Console().width))
    console.print(table)
    if len(rows) > limit:
        click.echo(f"({len(rows) - limit} more rows; use --format csv for all)")
    elif (
        console.measure(table, options=console.options.update_width(10**6)).maximum > console.width
    ):
        click.echo(
            "(wrapped to the terminal's width: --format csv or json keeps each value on one line)",
            err=True,
        )


def json_values(value):
    """``value`` with every non-finite float (NaN, ±inf) as ``None``, at any depth: JSON
    has no NaN, and parsers reject it."""
    import math

    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_values(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_values(v) for v in value]
    return value


def print_query(name: str, title: str, settings, columns: tuple[str, ...] = ()) -> None:
    """A named query of sql/ against the workspace's lake, as a table: ``columns`` of it
    (all when empty), picked from its result, so no SQL is written here."""
    from pipeline import query_sandbox
    from pipeline.queries import named_query

    con = query_sandbox.connect(settings.open_lake())
    rel = con.sql(named_query(name))
    keep = [rel.columns.index(c) for c in columns] if columns else range(len(rel.columns))
    rows = [[r[i] for i in keep] for r in rel.fetchall()]
    print_table([rel.columns[i] for i in keep], rows, title=title)


def print_records(title: str, records: list[dict]) -> None:
    """Rows of dicts (one key set) as a table."""
    if not records:
        click.echo(f"{title}: nothing")
        return
    cols = list(records[0])
    print_table(cols, [[r[c] for c in cols] for r in records], len(records), title)
