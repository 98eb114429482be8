"""The README's promises: two commands, torch pinned first, CI running the same tests."""

import re
import tomllib

from tests.conftest import ROOT


def _command(marker: str) -> str:
    text = (ROOT / "README.md").read_text()
    m = re.search(rf"<!-- {marker} -->\s*```bash\n(.+?)\n```", text, re.S)
    assert m, f"README.md has no {marker} block"
    return m.group(1).strip()


def test_readme_commands_set_up_from_scratch_with_cpu_torch_first():
    for marker, tail in (
        ("main-command", "dvse demo"),
        # the 25 slowest, in CI's log; the flow tests' group on one worker (one server)
        ("test-command", "pytest -n auto --dist loadgroup --durations=25"),
    ):
        cmd = _command(marker)
        assert cmd.startswith("python3 -m venv .venv && ")
        assert cmd.endswith(tail)
        steps = cmd.split(" && ")
        torch = next(i for i, s in enumerate(steps) if "torch==2.13.0" in s)
        project = next(i for i, s in enumerate(steps) if "install -e" in s)
        assert torch < project


def test_ci_runs_the_readme_test_command():
    ci = (ROOT / ".ci" / "run").read_text()
    assert "<!-- test-command -->" in ci and 'bash -c "$test_command"' in ci
    assert "-eq 5" in ci  # pytest's "no tests collected" fails CI


def test_declared_torch_range_admits_the_local_cpu_build():
    deps = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["dependencies"]
    torch = next(d for d in deps if d.startswith("torch"))
    lo = re.search(r">=([\d.]+)", torch).group(1)
    hi = re.search(r"<([\d.]+)", torch).group(1)
    as_tuple = lambda v: tuple(int(x) for x in v.split("."))  # noqa: E731
    assert as_tuple(lo) <= (2, 13, 0) < as_tuple(hi)
