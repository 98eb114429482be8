"""Importing the platform's modules does nothing: no environment variable set, no
settings resolved (a broken settings file must not break an import), no heavy library
pulled in by `dvse --help`."""

import json
import os
import subprocess
import sys

from tests.conftest import ROOT

MODULES = [
    "flows.cli",
    "flows.tracking",
    "flows.orchestration",
    "flows.registry",
    "flows.environment",
    "pipeline.settings",
    "pipeline.constants",
    "model.runs",
]


def _child(code: str, env: dict) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, env=env, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_imports_leave_the_environment_and_settings_alone(tmp_path):
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("DVSE_", "DO_NOT_TRACK", "MLFLOW_", "PREFECT_"))
    }
    env["DVSE_SIMULATE__HOURS"] = "-1"  # invalid: resolving settings would raise
    env["DVSE_SETTINGS"] = str(tmp_path / "missing.toml")  # and so would reading this
    code = (
        "import json, os\n"
        "before = dict(os.environ)\n"
        f"for m in {MODULES!r}: __import__(m)\n"
        "changed = sorted(k for k in set(before) | set(os.environ)"
        " if before.get(k) != os.environ.get(k))\n"
        "print(json.dumps({'changed': changed}))\n"
    )
    assert _child(code, env) == {"changed": []}


def test_the_cli_group_imports_no_heavy_library():
    code = (
        "import json, sys\n"
        "import flows.cli\n"
        "heavy = ('torch', 'mlflow', 'prefect', 'duckdb', 'pyarrow', 'pandas', 'numpy')\n"
        "print(json.dumps(sorted(m for m in heavy if m in sys.modules)))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True
    )
    assert json.loads(out.stdout.strip().splitlines()[-1]) == []


def test_the_shared_names_have_one_owner():
    """The layers' own tables of splits, flows and models list exactly the names of
    pipeline.constants (a name added in one place only fails here)."""
    from flows.orchestration import FLOWS
    from model.train import TrainConfig
    from model.zoo import ARCHS
    from pipeline import constants
    from pipeline.settings import SimulateSettings
    from pipeline.splits import KINDS

    assert tuple(KINDS) == constants.SPLIT_KINDS
    assert tuple(FLOWS) == constants.FLOW_NAMES
    assert tuple(f.name for f in FLOWS.values()) == constants.FLOW_NAMES
    assert ARCHS == constants.MODEL_NAMES
    assert TrainConfig.model_fields["arch"].annotation.__args__ == constants.MODEL_NAMES
    assert SimulateSettings.model_fields["format"].annotation.__args__ == constants.SIM_FORMATS


def _imports_of_the_packages() -> dict[str, set[str]]:
    """Every module of pipeline/, model/ and flows/ and the platform modules it imports,
    at module level or inside a function alike (``import a.b``, ``from a import b``)."""
    import ast

    modules = {}
    for pkg in ("pipeline", "model", "flows"):
        for path in (ROOT / pkg).rglob("*.py"):
            parts = path.relative_to(ROOT).with_suffix("").parts
            modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                found |= {a.name for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
                found.add(node.module)
                found |= {f"{node.module}.{a.name}" for a in node.names}
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def test_the_layers_import_downward_and_no_module_imports_itself_back():
    """flows -> model -> pipeline, never upward, and no circle of imports between two
    modules (before: model.networks <-> model.streaming, model.evaluate <-> model.plots)."""
    graph = _imports_of_the_packages()
    rank = {"pipeline": 0, "model": 1, "flows": 2}
    upward = [
        (a, b)
        for a, deps in graph.items()
        for b in deps
        if rank[b.split(".")[0]] > rank[a.split(".")[0]]
    ]
    assert upward == []
    # a package's __init__ is not a circle with its own modules
    circles = sorted(
        (a, b)
        for a, deps in graph.items()
        for b in deps
        if a < b
        and a in graph.get(b, set())
        and not (a.startswith(b + ".") or b.startswith(a + "."))
    )
    assert circles == []


def test_gravity_and_the_speed_limit_are_typed_once():
    """One value of gravity and one speed limit, in pipeline.constants (before: 9.80665 in
    four files and 9.81 in three; 70.0 in model.streaming and pipeline.validate)."""
    import ast

    from pipeline import constants

    typed = []
    for pkg in ("pipeline", "model", "flows", "benchmarks"):
        for path in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(path.read_text())):
                value = node.value if isinstance(node, ast.Constant) else None
                if isinstance(value, float) and value in (9.81, 9.80665, 9.8, 70.0):
                    typed.append((str(path.relative_to(ROOT)), value))
    assert sorted(typed) == [("pipeline/constants.py", 9.80665), ("pipeline/constants.py", 70.0)]
    assert constants.GRAVITY == 9.80665
