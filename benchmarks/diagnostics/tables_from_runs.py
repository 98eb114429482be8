"""The benchmark's tables and findings (model.report) from runs that already finished, in
one or more workdirs, without training anything: e.g. a new DVSE against the baselines of
an earlier `dvse benchmark` on the same lake and split (the findings pair windows, so the
runs must share the split's test windows: same lake, same `dvse splits`).

    python benchmarks/diagnostics/tables_from_runs.py OUT.md \\
        --entry physics=WORKDIR_A:physics --entry deeptrack=WORKDIR_A:deeptrack \\
        --entry dvse=WORKDIR_B:20261214-0601

``--entry NAME=WORKDIR:WHICH``: NAME is an entry of model.benchmark (accuracy or
ablations); WHICH picks run folders under WORKDIR/runs, one per training seed: a model
name as results call it (``dvse``, ``deeptrack``, ``dvse[no_mtn]``: every run of it), or
comma-separated run-id prefixes.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from model import report
from model.benchmark import ENTRIES, Outcome, runs_of, seed_run_from
from pipeline.settings import load_settings


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", type=Path, help="Markdown file to write")
    ap.add_argument("--entry", action="append", required=True, metavar="NAME=WORKDIR:WHICH")
    args = ap.parse_args()
    outcomes = []
    for spec in args.entry:
        name, _, rest = spec.partition("=")
        workdir, _, which = rest.partition(":")
        entry = next(
            (e for e in ENTRIES if e.name == name and e.suite in ("accuracy", "ablations", "mix")),
            None,
        )
        if entry is None or not which:
            raise SystemExit(f"--entry {spec!r}: expected NAME=WORKDIR:WHICH, NAME an entry")
        try:
            lake = load_settings(workdir=Path(workdir)).open_lake()
            runs = [seed_run_from(d, lake) for d in runs_of(Path(workdir), which)]
        except LookupError as e:
            raise SystemExit(str(e)) from None
        outcomes.append(Outcome(entry, runs))
        print(f"{name}: {', '.join(r.run_id for r in runs)}")
    text = report.body(outcomes)
    args.out.write_text(text)
    found = sum(line.startswith("- ") for line in text.splitlines())
    print(f"{args.out}: {found} findings")


if __name__ == "__main__":
    main()
