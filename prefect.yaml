# Prefect deployments of the DVSE Platform: the flows of flows/orchestration.py, through
# flows/deployments.py (which gives them the task runner of the worker's settings).
#
# Production: the `worker` service of docker-compose.yml registers these with
# `prefect deploy --all` and runs them from the `dvse-process` work pool.
# Locally, `dvse serve` serves the scheduled ones (ingest, nightly) from one process with
# no work pool, and `dvse flow NAME` runs any of them once.
name: dvse-platform
prefect-version: 3.9.4

build: null
push: null
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: /app  # the repository inside the platform image (see Dockerfile)

definitions:
  work_pool: &process_pool
    name: dvse-process
    work_queue_name: default

deployments:
  - name: ingest
    description: >-
      Every 15 minutes, ingest what is new: the upload service's queue (incoming/, listed
      by key) and the inbox (then drained); run with `uploads` by the service for each
      completed upload. One task per upload, with retries, on the task runner (Dask).
    entrypoint: flows/deployments.py:ingest_flow
    work_pool: *process_pool
    schedules:
      - interval: 900
  - name: nightly
    description: >-
      Compact the lake, build the dataset, train DVSE, evaluate it and promote it to `champion` only if it
      beats the current champion on the same test split.
    entrypoint: flows/deployments.py:nightly_flow
    work_pool: *process_pool
    schedules:
      - cron: "0 2 * * *"
        timezone: UTC
  - name: lake-maintenance
    description: >-
      Compact and Z-order the lake's Delta tables, then vacuum files no version of the
      retention period reads (the nightly flow runs it first; also on demand).
    entrypoint: flows/deployments.py:lake_maintenance_flow
    work_pool: *process_pool
  - name: build-dataset
    description: The trajectory split of the lake as it is now, and its shards.
    entrypoint: flows/deployments.py:build_dataset_flow
    work_pool: *process_pool
  - name: train
    description: Train one model config (parameters arch, overrides, epochs).
    entrypoint: flows/deployments.py:train_flow
    work_pool: *process_pool
  - name: evaluate
    description: The outage protocol on a run (latest, champion or an id).
    entrypoint: flows/deployments.py:evaluate_flow
    work_pool: *process_pool
  - name: benchmark
    description: The paper's tables, entries as parallel tasks.
    entrypoint: flows/deployments.py:benchmark_flow
    work_pool: *process_pool
    parameters:
      quick: false
