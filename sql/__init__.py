"""The platform's DuckDB queries, one ``.sql`` file each, shipped as package data.

Catalog views over the lake (``catalog.sql``), the ``windows`` table macro, split
assignment (``candidate_windows.sql``, ``splits_*.sql``), data selections, statistics and
the analysts' named queries (``results_*.sql``, run by ``dvse query NAME``). Each file
starts with a comment saying what it returns and its parameters. Code never builds a path
to them: ``pipeline.queries.sql_text(NAME)`` reads ``NAME.sql`` through
:mod:`importlib.resources`, so an installed wheel reads its own copies. Installed, the
package is named ``dvse_sql`` (pyproject.toml): a top-level ``sql`` would collide with
jupysql's.
"""
