"""``dvse query``: read-only SQL against the lake, for analysts and scripts."""

from __future__ import annotations

import json
import re
from pathlib import Path

import click

from flows.cli.options import CONTEXT, State, pairs
from flows.cli.render import json_values, print_table
from pipeline.errors import BadValue, DvseError


class _SqlCommand(click.Command):
    """Takes SQL that starts with a ``--`` comment as the argument it is: such a token
    (``--`` then a space or a line end) goes behind a ``--``, so click reads it as SQL;
    any other unknown ``--option`` is still "No such option"."""

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        for i, arg in enumerate(args):
            if arg == "--":
                break
            if len(arg) > 2 and arg.startswith("--") and arg[2].isspace():
                args = [*args[:i], *args[i + 1 :], "--", arg]
                break
        return super().parse_args(ctx, args)


@click.command(cls=_SqlCommand, context_settings=CONTEXT)
@click.argument("sql", required=False)
@click.option(
    "--file",
    "sql_file",
    type=click.Path(path_type=Path, dir_okay=False, exists=True),
    default=None,
    help="Read the SQL from this file instead of the argument.",
)
@click.option(
    "--format",
    "fmt",
    type=click.Choice(["table", "csv", "json"]),
    default="table",
    show_default=True,
    help="Output format.",
)
@click.option(
    "--limit",
    type=click.IntRange(min=1),
    default=1000,
    show_default=True,
    help="Most rows printed in table format.",
)
@click.option(
    "--param",
    "params",
    multiple=True,
    metavar="NAME=VALUE",
    help="A $NAME parameter of a named query (repeatable).",
)
@click.option(
    "--list",
    "list_queries",
    is_flag=True,
    help="List the named queries: each one's description and parameters.",
)
@click.pass_obj
def query(
    state: State,
    sql: str | None,
    sql_file: Path | None,
    fmt: str,
    limit: int,
    params: tuple[str, ...],
    list_queries: bool,
) -> None:
    """Run read-only SQL, or a named query of sql/, against the lake's catalog views.

    Only SELECT (and EXPLAIN SELECT) runs, over the views and macros below; writes,
    file-reading functions and anything outside the lake are refused (docs/lake.md).

    Views: uploads, trajectories, imu, gnss, quarantine, splits, results, test_evaluations
    (sql/catalog.sql), the table macros windows(window_s) and latest_breakdown(kind).
    Named queries are sql/*.sql files without their extension (and without `results_`
    for the analysts' ones):
    `dvse query stats_split_hours --param digest=ab12`, `dvse query leaderboard`,
    `dvse query by_device_class`, `dvse query by_speed_band`, `dvse query change`;
    `dvse query --list` lists them all with their parameters.
    SQL may start with a `--` comment; `--file q.sql` reads it from a file.

        dvse query "SELECT source_format, count(*) FROM trajectories GROUP BY 1"
    """
    import duckdb

    from pipeline import query_sandbox
    from pipeline.queries import named_queries, named_query, sql_parameters

    if list_queries:
        listed = [
            {"name": q.name, "parameters": ", ".join(q.parameters), "description": q.description}
            for q in named_queries()
        ]
        _emit(
            ["name", "parameters", "description"],
            [list(r.values()) for r in listed],
            fmt,
            len(listed),
        )
        return
    if (sql is None) == (sql_file is None):
        raise click.UsageError("give the SQL (or a named query) or --file FILE, one of them")
    if sql_file is not None:
        sql = sql_file.read_text()
    bound = dict(pairs(params, "--param"))  # a usage error before anything is opened
    settings = state.existing()
    lake = settings.open_lake().init()
    con = query_sandbox.connect(lake)
    if sql_file is None and re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", sql.strip()):
        named = named_query(sql.strip())
        if named is None:  # one word is a name, never SQL
            raise BadValue(
                f"no such named query {sql.strip()!r}{_did_you_mean(sql.strip())} "
                "(dvse query --list)"
            )
        sql = named
    missing = sorted(sql_parameters(sql) - set(bound))
    if missing:
        raise BadValue(f"query needs --param {' --param '.join(m + '=...' for m in missing)}")
    query_sandbox.check(con, sql)
    try:
        rel = con.sql(sql, params=bound or None)
    except duckdb.Error as exc:
        raise DvseError(f"query failed: {str(exc).splitlines()[0]}") from None
    if rel is None:
        return
    _emit(rel.columns, rel.fetchall(), fmt, limit)


def _emit(cols: list[str], rows: list, fmt: str, limit: int) -> None:
    if fmt == "json":
        records = [dict(zip(cols, r, strict=True)) for r in rows]
        click.echo(json.dumps(json_values(records), default=str, indent=2, allow_nan=False))
    elif fmt == "csv":
        import csv
        import io

        buf = io.StringIO()
        w = csv.writer(buf)
        w.writerow(cols)
        w.writerows(rows)
        click.echo(buf.getvalue(), nl=False)
    else:
        print_table(cols, rows, limit)


def _did_you_mean(name: str) -> str:
    import difflib

    from pipeline.queries import named_queries

    close = difflib.get_close_matches(name, [q.name for q in named_queries()], n=3, cutoff=0.6)
    return f"; did you mean {' or '.join(close)}?" if close else ""
