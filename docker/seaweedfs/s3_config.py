"""The S3 identities of the stack's SeaweedFS (its ``-s3.config`` file), from .env's keys.

One key per user, each allowed only what it needs (SeaweedFS actions, scoped to a bucket
or a prefix of one):

    admin     creates the buckets (s3-init), nothing else uses it
    mlflow    MLflow's artifacts bucket
    lake      the ingestion worker and Dask workers: the lake's bucket (tables,
              quarantine, incoming/, ingested/)
    api       the upload service: incoming/ of the lake's bucket only (it presigns the
              phones' part URLs with this key, so a phone can write nowhere else)
    reader    analysts: read and list the lake's bucket, write nothing

    python docker/seaweedfs/s3_config.py /config/s3.json
"""

from __future__ import annotations

import json
import os
import sys


def identities(env: dict[str, str]) -> dict:
    lake, mlflow = env["LAKE_BUCKET"], env["MLFLOW_BUCKET"]

    def ident(name: str, key: str, actions: list[str]) -> dict:
        creds = {"accessKey": env[f"{key}_ACCESS_KEY"], "secretKey": env[f"{key}_SECRET_KEY"]}
        return {"name": name, "credentials": [creds], "actions": actions}

    return {
        "identities": [
            ident("admin", "S3_ADMIN", ["Admin", "Read", "Write", "List", "Tagging"]),
            ident("mlflow", "MLFLOW_S3", [f"Read:{mlflow}", f"Write:{mlflow}", f"List:{mlflow}"]),
            ident("lake", "LAKE_S3", [f"Read:{lake}", f"Write:{lake}", f"List:{lake}"]),
            ident("api", "API_S3", [f"Write:{lake}/incoming/*", f"Read:{lake}/incoming/*"]),
            ident("reader", "READER_S3", [f"Read:{lake}", f"List:{lake}"]),
        ]
    }


if __name__ == "__main__":
    target = sys.argv[1]
    fd = os.open(target, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        json.dump(identities(dict(os.environ)), fh, indent=2)
