"""The repository's queries: the ``sql/`` folder, installed as the package ``dvse_sql``
(pyproject.toml), read as package data (an installed wheel reads its own copies, never the
source tree's: ``tests/test_wheel.py``). ``dvse query NAME`` runs the named ones; the
platform's code reads the others by name (:func:`sql_text`).
"""

from __future__ import annotations

import importlib.resources
import re
from dataclasses import dataclass

SQL_PACKAGE = "dvse_sql"  # the repository's sql/ folder, as installed (pyproject.toml)


def sql_text(name: str) -> str:
    """The text of the query ``sql/NAME.sql``. The folder is installed as the package
    ``dvse_sql`` (pyproject.toml), its queries package data read through
    :mod:`importlib.resources`, so an installed wheel finds its own copies, never the
    source tree's (``tests/test_wheel.py``)."""
    return (importlib.resources.files(SQL_PACKAGE) / f"{name}.sql").read_text(encoding="utf-8")


def named_query(name: str) -> str | None:
    """The text of the named query ``sql/NAME.sql`` (or ``sql/results_NAME.sql``, the
    analysts' queries: ``leaderboard``, ``by_device_class`` ...), ``None`` if there is none."""
    if not re.fullmatch(r"[a-z_][a-z0-9_]*", name):
        return None
    queries = importlib.resources.files(SQL_PACKAGE)
    for candidate in (name, f"results_{name}"):
        if (queries / f"{candidate}.sql").is_file():
            return sql_text(candidate)
    return None


@dataclass(frozen=True)
class NamedQuery:
    name: str  # as `dvse query NAME` takes it (the analysts' without `results_`)
    description: str  # the first sentence of its leading comment
    parameters: tuple[str, ...]


def named_queries() -> list[NamedQuery]:
    """The queries ``dvse query NAME`` runs: every ``sql/*.sql`` that is one SELECT over
    the catalog (not a view or macro definition, nor a split's step, which reads a
    temporary table of pipeline.splits), the analysts' (``results_*``) first."""
    out = []
    for f in importlib.resources.files(SQL_PACKAGE).iterdir():
        if not f.name.endswith(".sql"):
            continue
        text = f.read_text(encoding="utf-8")
        comment = " ".join(
            line.removeprefix("--").strip() for line in text.splitlines() if line.startswith("--")
        )
        body = "\n".join(line for line in text.splitlines() if not line.startswith("--"))
        if not body.lstrip().upper().startswith(("SELECT", "WITH")) or "candidate_windows" in body:
            continue
        first = re.split(r"(?<!e\.g\.)(?<!i\.e\.)(?<=\.)\s", comment + " ", maxsplit=1)[0]
        name = f.name.removesuffix(".sql")
        out.append(
            NamedQuery(name.removeprefix("results_"), first, tuple(sorted(sql_parameters(body))))
        )
    return sorted(out, key=lambda q: (q.name not in _ANALYSTS, q.name))


_ANALYSTS = ("leaderboard", "by_device_class", "by_speed_band", "change")


def sql_parameters(sql: str) -> set[str]:
    """The ``$name`` parameters a query of ``sql/`` expects."""
    return set(re.findall(r"\$(\w+)", sql))
