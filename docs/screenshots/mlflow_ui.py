"""Screenshots of the MLflow UI for docs/tracking.md: a DVSE run's page (its grouped
metrics, params, datasets and registered model), the data it was trained and scored on
(the datasets drawer), its model-metrics tab (a chart section per metric group) and the
registered model version (its signature).

    python docs/screenshots/mlflow_ui.py                       # a small demo workspace
    python docs/screenshots/mlflow_ui.py --workdir dvse-work   # an existing one

Without ``--workdir`` (or where it holds no ``mlflow.db``) it runs ``dvse demo`` on a
small setting in a temporary folder (3 drivers, 0.1 h each, 2 epochs: about 3 minutes on
2 cores), then scores the champion once more with a random phone placement, so the run
has two evaluation groups and two evaluation inputs. It starts ``mlflow server`` on the
workspace's SQLite store (port 5055), finds the latest registered DVSE run of the
``training`` experiment and its version, and drives headless Chromium (Debian:
``apt-get install chromium``) over the DevTools protocol (``websockets``, which Prefect
installs): the UI's "Model training" view, its assistant panel closed, the datasets
drawer opened, the schema expanded, the chart sections other than ``train`` and ``val``
collapsed. The PNGs go to ``docs/img/mlflow_*.png``, quantized to a palette to stay
small. Nothing but the local machine is reached.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import itertools
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_BYTES = 400_000
WIDTH = 1600

# The UI's own settings (its localStorage): the model-training view, no assistant panel
UI_STATE = {
    "mlflow.workflowType_v1": '"machine_learning"',
    "mlflow.assistant.panelOpen_v1": "false",
    "mlflow.assistant.fab.autoOpenedOnFirstLoad_v1": "true",
}
CLOSE_ASSISTANT = """(() => { const b = document.querySelector(
  '[data-component-id="mlflow.assistant.chat_panel.close"]'); if (b) b.click(); return true; })()"""
# the run page's first dataset opens the drawer of all; then pick the evaluation's
OPEN_DATASETS = """(() => { const d = document.querySelector(
  '[data-component-id$="experimentviewdatasetwithcontext.tsx_41"]');
  if (!d) return false; d.click(); return true; })()"""
PICK_EVALUATION = """(() => { const e = Array.from(document.querySelectorAll("*")).find(
  e => e.children.length < 3 && e.textContent.startsWith("evaluation-test ("));
  if (!e) return false; e.click(); return true; })()"""
KEEP_SECTIONS = """(() => { for (const h of document.querySelectorAll("div[aria-expanded=true]")) {
  const name = h.textContent.replace(/\\(\\d+\\).*$/, "");
  if (!["train", "val"].includes(name)) h.click(); } return true; })()"""
# every chart card of the open sections drawn (a Plotly plot each, no spinner left)
CHARTS_DRAWN = """(() => { const cards = document.querySelectorAll(
  '[data-component-id="fullscreen_button_chartcard"]').length;
  return cards > 0 && document.querySelectorAll(".js-plotly-plot").length >= cards; })()"""
EXPAND_SCHEMA = """(() => { const hits = Array.from(document.querySelectorAll("*")).filter(
  e => /^(Inputs|Outputs) \\(\\d+\\)$/.test(e.textContent.trim()));
  const inner = hits.filter(e => !hits.some(o => o !== e && e.contains(o)));
  for (const e of inner) e.dispatchEvent(new MouseEvent("click", {bubbles: true}));
  return inner.length > 0; })()"""


def dvse(workdir: Path, *args: str) -> None:
    cmd = [sys.executable, "-m", "flows.cli", "--workdir", str(workdir), *args]
    subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def make_workspace(workdir: Path) -> None:
    """``dvse demo`` small, and one more evaluation of its DVSE run (another group)."""
    dvse(workdir, "demo", "--drivers", "3", "--hours", "0.1", "--epochs", "2", "-q")
    dvse(workdir, "evaluate", "--run", "champion", "--placement", "random", "--seed", "1", "-q")


def find_run(workdir: Path) -> tuple[str, str, str, str]:
    """``(experiment id, MLflow run id, model name, version)``: the latest DVSE run of
    the ``training`` experiment with a registry version, and that version."""
    from flows.registry import MODEL_NAME
    from flows.tracking import TRAINING, connect_mlflow
    from pipeline.settings import load_settings

    mlflow = connect_mlflow(load_settings(workdir=workdir))
    runs = mlflow.search_runs(
        experiment_names=[TRAINING],
        filter_string="tags.model = 'dvse'",
        order_by=["attributes.start_time DESC"],
        output_format="list",
    )
    client = mlflow.MlflowClient()
    for run in runs:
        versions = client.search_model_versions(
            f"name = '{MODEL_NAME}' and run_id = '{run.info.run_id}'"
        )
        if versions:
            v = max(versions, key=lambda mv: int(mv.version))
            return run.info.experiment_id, run.info.run_id, MODEL_NAME, str(v.version)
    raise SystemExit(f"{workdir}: no registered DVSE run (run `dvse demo`)")


def wait_http(url: str, proc: subprocess.Popen, what: str, seconds: float = 60) -> None:
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=2):
                return
        except OSError:
            if proc.poll() is not None:
                raise SystemExit(f"{what} exited ({proc.returncode})") from None
            time.sleep(0.5)
    raise SystemExit(f"{what} did not answer in {seconds:.0f} s")


def start_server(db: Path, port: int) -> subprocess.Popen:
    env = {**os.environ, "MLFLOW_SERVER_ENABLE_JOB_EXECUTION": "false"}
    server = subprocess.Popen(
        [
            *(sys.executable, "-m", "mlflow", "server", "--backend-store-uri", f"sqlite:///{db}"),
            *("--host", "127.0.0.1", "--port", str(port), "--workers", "1"),
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        wait_http(f"http://127.0.0.1:{port}/health", server, "mlflow server")
    except SystemExit:
        server.terminate()
        raise
    return server


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Browser:
    """Headless Chromium, one page, spoken to over the DevTools protocol."""

    def __init__(self, profile: str):
        from websockets.sync.client import connect

        chromium = shutil.which("chromium") or shutil.which("chromium-browser")
        if chromium is None:
            raise SystemExit("no chromium (apt-get install -y chromium)")
        port = free_port()
        self.proc = subprocess.Popen(
            [
                *(chromium, "--headless=new", "--no-sandbox", "--disable-gpu", "--hide-scrollbars"),
                *(f"--user-data-dir={profile}", f"--remote-debugging-port={port}"),
                *(f"--window-size={WIDTH},1200", "about:blank"),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        wait_http(f"http://127.0.0.1:{port}/json/version", self.proc, "chromium")
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list") as r:
            pages = json.load(r)
        url = next(p["webSocketDebuggerUrl"] for p in pages if p["type"] == "page")
        self.stack = contextlib.ExitStack()
        self.ws = self.stack.enter_context(connect(url, max_size=None, open_timeout=30))
        self.ids = itertools.count(1)

    def call(self, method: str, **params) -> dict:
        i = next(self.ids)
        self.ws.send(json.dumps({"id": i, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=60))
            if msg.get("id") == i:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def js(self, expression: str):
        out = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return out.get("result", {}).get("value")

    def wait(self, expression: str, what: str, seconds: float = 60) -> None:
        deadline = time.monotonic() + seconds
        while not self.js(expression):
            if time.monotonic() > deadline:
                raise SystemExit(f"gave up waiting for {what}")
            time.sleep(0.5)

    def goto(self, url: str, height: int, pattern: str) -> None:
        """Open ``url`` at ``WIDTH`` x ``height`` and wait for the regular expression
        ``pattern`` in the page's text."""
        self.call(
            "Emulation.setDeviceMetricsOverride",
            width=WIDTH,
            height=height,
            deviceScaleFactor=1,
            mobile=False,
        )
        self.call("Page.navigate", url=url)
        test = f"document.body && new RegExp({pattern!r}).test(document.body.textContent)"
        self.wait(test, repr(pattern))
        self.js(CLOSE_ASSISTANT)

    def act(self, expression: str, what: str, settle: float = 2) -> None:
        self.wait(expression, what)
        time.sleep(settle)

    def screenshot(self, out: Path, settle: float = 4) -> None:
        # the pointer off the page (no chart's hover toolbar), then let it settle
        self.call("Input.dispatchMouseEvent", type="mouseMoved", x=WIDTH - 1, y=1)
        time.sleep(settle)
        data = self.call("Page.captureScreenshot", format="png")["data"]
        out.write_bytes(base64.b64decode(data))
        shrink(out)

    def close(self) -> None:
        self.stack.close()
        self.proc.terminate()
        self.proc.wait(timeout=30)


def shrink(png: Path) -> None:
    """A 256-colour palette (the UI's flat colours survive it), halved if still large."""
    from PIL import Image

    image = Image.open(png).convert("RGB")
    image.quantize(256).save(png, optimize=True)
    if png.stat().st_size > MAX_BYTES:
        half = image.resize((image.width // 2, image.height // 2), Image.LANCZOS)
        half.quantize(256).save(png, optimize=True)


def take(browser: Browser, base: str, out: Path, exp: str, run: str, name: str, v: str):
    page = f"{base}/#/experiments/{exp}/runs/{run}"
    browser.goto(page, 1900, "train/loss")
    browser.screenshot(out / "mlflow_run.png")
    yield out / "mlflow_run.png", page
    browser.goto(page, 1100, "train/loss")
    browser.act(OPEN_DATASETS, "the datasets")
    browser.act(PICK_EVALUATION, "the evaluation's dataset")
    browser.screenshot(out / "mlflow_run_datasets.png")
    yield out / "mlflow_run_datasets.png", page + " (Datasets)"
    charts = f"{page}/model-metrics"
    browser.goto(charts, 1700, r"val\(\d+\)Add chart")
    browser.act(KEEP_SECTIONS, "the chart sections")
    browser.act(CHARTS_DRAWN, "the charts")
    browser.screenshot(out / "mlflow_run_metrics.png")
    yield out / "mlflow_run_metrics.png", charts
    version = f"{base}/#/models/{name}/versions/{v}"
    browser.goto(version, 1100, r"Inputs \(\d+\)")
    browser.act(EXPAND_SCHEMA, "the schema")
    browser.screenshot(out / "mlflow_model_version.png")
    yield out / "mlflow_model_version.png", version


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--workdir", type=Path, help="a workspace (default: a small demo)")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "img")
    parser.add_argument("--port", type=int, default=5055)
    args = parser.parse_args()
    for key in ("DO_NOT_TRACK", "MLFLOW_DISABLE_TELEMETRY"):
        os.environ.setdefault(key, "true")
    with tempfile.TemporaryDirectory() as tmp:
        workdir = (args.workdir or Path(tmp) / "ws").resolve()
        if not (workdir / "mlflow.db").is_file():
            print(f"workspace: dvse demo (small) in {workdir}")
            make_workspace(workdir)
        exp, run, name, version = find_run(workdir)
        print(f"run {run} (experiment {exp}), model {name} version {version}")
        args.out.mkdir(parents=True, exist_ok=True)
        base = f"http://127.0.0.1:{args.port}"
        server = start_server(workdir / "mlflow.db", args.port)
        browser = None
        try:
            browser = Browser(str(Path(tmp) / "chromium"))
            browser.goto(f"{base}/#/", 1200, "MLflow")  # the origin, for its localStorage
            for key, value in UI_STATE.items():
                browser.js(f"localStorage.setItem({key!r}, {value!r})")
            browser.call("Page.reload")  # the app reads them as it starts
            time.sleep(2)
            for png, url in take(browser, base, args.out, exp, run, name, version):
                print(f"{png}: {png.stat().st_size / 1000:.0f} kB ({url})")
        finally:
            if browser is not None:
                browser.close()
            server.terminate()
            server.wait(timeout=30)


if __name__ == "__main__":
    main()
