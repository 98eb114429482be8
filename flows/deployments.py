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


def _with_settings_runner(name: str):
    try:
        runner = task_runner(load_settings())
    except ConfigError:
        return FLOWS[name]
    return FLOWS[name].with_options(task_runner=runner)


ingest_flow = _with_settings_runner("ingest")
build_dataset_flow = FLOWS["build-dataset"]
train_flow = FLOWS["train"]
evaluate_flow = FLOWS["evaluate"]
benchmark_flow = _with_settings_runner("benchmark")
nightly_flow = FLOWS["nightly"]
