"""The flows as the deployments of prefect.yaml run them (their entrypoints): each with the
task runner of the settings that the worker's environment resolves.

Importing this module resolves the settings: it is the deployments' composition root,
the one module that does so at import (flows/orchestration.py does not). Settings that do
not resolve on a worker leave the flows' own default, four threads.
"""

from __future__ import annotations

from flows.orchestration import FLOWS, task_runner
from pipeline.errors import ConfigError
from pipeline.settings import load_settings


def _settings_runner():
    try:
        return task_runner(load_settings())
    except ConfigError:
        return None


_runner = _settings_runner()  # resolved once, for both flows that fan out tasks


def _with_runner(name: str):
    return FLOWS[name] if _runner is None else FLOWS[name].with_options(task_runner=_runner)


ingest_flow = _with_runner("ingest")
lake_maintenance_flow = FLOWS["lake-maintenance"]
build_dataset_flow = FLOWS["build-dataset"]
train_flow = FLOWS["train"]
evaluate_flow = FLOWS["evaluate"]
benchmark_flow = _with_runner("benchmark")
nightly_flow = FLOWS["nightly"]
