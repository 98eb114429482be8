# One image for the platform's services: the MLflow server, the Prefect server, the upload
# service, the Dask scheduler and workers, and the Prefect worker that runs the flows. CPU PyTorch (see README: install it first).
FROM python:3.11-slim

ENV PIP_NO_CACHE_DIR=1 PYTHONDONTWRITEBYTECODE=1 \
    DO_NOT_TRACK=true MLFLOW_DISABLE_TELEMETRY=true PREFECT_SERVER_ANALYTICS_ENABLED=false
WORKDIR /app
RUN pip install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
COPY pyproject.toml README.md ./
COPY pipeline pipeline
COPY model model
COPY flows flows
COPY sql sql
COPY prefect.yaml ./
COPY docker/healthcheck.py docker/healthcheck.py
COPY docker/seaweedfs/s3_config.py docker/seaweedfs/s3_config.py
# Not editable: the queries of sql/ are package data of the wheel (tests/test_wheel.py).
# The sources stay in /app for the worker, which loads prefect.yaml's entrypoints from there.
RUN pip install ".[production]"
