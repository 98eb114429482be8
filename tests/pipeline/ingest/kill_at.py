"""A test helper, run as a process: ingest an inbox with the settings of the environment
(``DVSE_LAKE__*``, ``DVSE_SECRET``) and kill itself (SIGKILL: no cleanup, no ``finally``)
right after its N-th commit to the lake::

    python -m tests.pipeline.ingest.kill_at N INBOX UPLOADS_PER_COMMIT

N = 0 never kills: a plain run. Prints the ingestion's statuses as JSON when not killed.
"""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path


def main() -> None:
    n, inbox, per_commit = int(sys.argv[1]), Path(sys.argv[2]), int(sys.argv[3])
    from pipeline import lake as lake_module
    from pipeline.ingest import Batching, discover, ingest_uploads
    from pipeline.settings import load_settings

    commits = [0]
    write = lake_module.Lake._write

    def counted(self, *args, **kwargs):
        write(self, *args, **kwargs)
        commits[0] += 1
        if commits[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)

    lake_module.Lake._write = counted
    settings = load_settings()
    results = ingest_uploads(
        discover([inbox]),
        settings.open_lake(),
        settings.quarantine_store(),
        settings.secret_bytes(),
        settings.ingest,
        batching=Batching(per_commit),
    )
    for r in results:  # why, for a test that fails
        if r.status not in ("ingested", "duplicate"):
            print(f"{r.path.name}: {r.status}: {r.reason}", file=sys.stderr)
    print(json.dumps({r.path.name: r.status for r in results}))
    from pipeline.lake import release

    release()
    # out without the interpreter's teardown, where a scanner thread of Arrow or
    # delta-rs left alive still aborts now and then ("terminate called without an active
    # exception": apache/arrow#34314), failing a run that did all it had to
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    main()
