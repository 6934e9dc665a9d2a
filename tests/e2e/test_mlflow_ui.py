"""The MLflow UI, in headless Chromium, shows the tiny grid logged to a tracking server.

Uses the server and grid run of tests/e2e/test_tracking_server.py (one per session). Checks
that, once *Model training* is chosen (MLflow 3.18's switch, remembered by the browser; its
UI ignores the experiment's ``mlflow.experimentKind`` tag), the experiment's plain address
opens on its runs table with the grid's parent run and, expanded, all its child runs; that
a filter on the task key lists baselines only; that a run's page lists its dataset (name,
digest, context); that a baseline and a transfer to the same robot open in the compare view;
and that the compare view's eval accuracy metric plots both curves against the step. Screenshots go to $SV_BENCH_UI_SCREENSHOTS (e.g. reports/mlflow_ui)
or the test's tmp folder.

Skipped when Chromium, chromedriver or selenium is missing (.ci/run installs
Debian's chromium and chromium-driver).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
import urllib.parse
from pathlib import Path

import pytest

from sv.tracking import DEFAULT_EXPERIMENT, Tracker

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"
FLAGS = ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
         "--disable-background-networking", "--disable-component-update", "--disable-sync", "--no-first-run",
         "--window-size=1600,1400"]

HAVE_BROWSER = Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()
# CI (.ci/run sets SV_BENCH_REQUIRE_BROWSER=1) must run this test: there a missing browser fails, never skips.
REQUIRED = os.environ.get("SV_BENCH_REQUIRE_BROWSER") == "1"
pytestmark = pytest.mark.skipif(not HAVE_BROWSER and not REQUIRED,
                                reason="chromium/chromedriver not installed (apt-get install chromium chromium-driver)")


@pytest.fixture(scope="session")
def served_ui(tmp_path_factory):
    from tests.e2e.test_tracking_server import served_tiny_grid

    return served_tiny_grid(tmp_path_factory.mktemp("served"))


@pytest.fixture
def browser(tmp_path):
    assert HAVE_BROWSER, f"SV_BENCH_REQUIRE_BROWSER=1 but {CHROMIUM} or {CHROMEDRIVER} is missing"
    from selenium import webdriver  # the test extra: a missing selenium is an error, not a skip
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    profile = tempfile.mkdtemp(prefix="sv-chromium-", dir=tmp_path)
    for flag in [*FLAGS, f"--user-data-dir={profile}"]:
        opts.add_argument(flag)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


def _shots(tmp_path) -> Path:
    folder = Path(os.environ.get("SV_BENCH_UI_SCREENSHOTS") or tmp_path)
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _close_assistant(driver) -> None:
    from selenium.webdriver.common.by import By

    for b in driver.find_elements(By.CSS_SELECTOR, "button[aria-label='Close']"):
        try:
            b.click()
        except Exception:  # noqa: BLE001 - the side panel is optional UI
            pass


@pytest.mark.xdist_group("served-tiny-grid")  # one server and grid run for both files
@pytest.mark.timeout(300)
def test_mlflow_ui_lists_grid_and_compares_baseline_with_transfer(served_ui, browser, tmp_path):
    from selenium.common.exceptions import TimeoutException
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    url, res = served_ui.server.url, served_ui.result
    tracker = Tracker(url, DEFAULT_EXPERIMENT)
    eid = tracker.experiment_id
    children = tracker.children(res.parent_run_id)
    parent_name = f"grid-{served_ui.grid.name}"
    shots = _shots(tmp_path)
    wait = WebDriverWait(browser, 60, poll_frequency=0.5)

    # A new browser opens on the GenAI view: choose Model training once (as a user does), then the
    # experiment's own address (no view in the query) opens the runs table: the parent run, then
    # expanded, its children.
    browser.get(f"{url}/#/experiments/{eid}")
    wait.until(lambda d: d.find_elements(By.XPATH, "//span[normalize-space(text())='Model training']"))[0].click()
    wait.until(lambda d: "workflowType=machine_learning" in d.current_url)
    browser.get("about:blank")
    browser.get(f"{url}/#/experiments/{eid}")

    def parent_row(d):  # (a rerun of the grid adds another, childless, parent run of the same name)
        return d.find_elements(By.CSS_SELECTOR, f"div[role='row'][row-id='{res.parent_run_id}']")

    row = wait.until(parent_row)[0]
    _close_assistant(browser)
    assert parent_name in row.text
    row.find_element(By.CSS_SELECTOR, "button[data-component-id*='runnamecellrenderer']").click()
    want = {r.run_id for r in children}

    def listed(d):
        ids = {e.get_attribute("row-id") for e in d.find_elements(By.CSS_SELECTOR, "div[role='row'][row-id]")}
        return ids if want <= ids else False

    wait.until(listed)
    names = {a.text.strip() for a in browser.find_elements(By.TAG_NAME, "a")}
    assert {r.tags["mlflow.runName"] for r in children} <= names
    browser.save_screenshot(str(shots / "runs_parent_and_children.png"))

    # A filter on the task key (the same for `sv-bench train` runs) lists the baselines only, under
    # their parent run.
    baselines = {r.run_id for r in children if r.params["kind"] == "baseline"}
    query = urllib.parse.quote("tags.task_key LIKE 'baseline/%'")
    browser.get(f"{url}/#/experiments/{eid}/runs?searchFilter={query}")

    def only_baselines(d):  # read in one script: the table re-renders while it loads (stale elements)
        ids = set(d.execute_script("return [...document.querySelectorAll(\"div[role='row'][row-id]\")]"
                                   ".map(e => e.getAttribute('row-id'))")) - {res.parent_run_id}
        return ids if ids and ids <= baselines else False

    wait.until(parent_row)
    try:  # still expanded from above (the browser remembers it), or collapsed: expand it
        WebDriverWait(browser, 10, poll_frequency=0.5).until(only_baselines)
    except TimeoutException:
        wait.until(parent_row)[0].find_element(By.CSS_SELECTOR, "button[data-component-id*='runnamecellrenderer']").click()
    assert wait.until(only_baselines)
    _close_assistant(browser)
    browser.save_screenshot(str(shots / "runs_filtered_by_task_key.png"))

    # A run's page lists the datasets it read (MLflow dataset inputs), with their digest and context.
    transfer = max((r for r in children if r.params["kind"] == "transfer"), key=lambda r: int(r.params["datasize"]))
    inputs = {d.context: d for d in tracker.inputs(transfer.run_id)}
    assert set(inputs) == {"train", "eval"} and inputs["train"].rows == int(transfer.params["datasize"])
    browser.get(f"{url}/#/experiments/{eid}/runs/{transfer.run_id}")
    shown = f"{inputs['train'].name} ({inputs['train'].digest})"  # the eval split is behind "+1"
    wait.until(lambda d: shown in d.find_element(By.TAG_NAME, "body").text)
    _close_assistant(browser)
    body = browser.find_element(By.TAG_NAME, "body").text
    assert body.split(shown, 1)[1].split()[:2] == ["Train", "+1"]
    browser.save_screenshot(str(shots / "run_datasets.png"))

    # Compare a baseline with a transfer to the same robot at the same data size.
    target, n = transfer.params["target"], transfer.params["datasize"]
    baseline = next(r for r in children if r.params["kind"] == "baseline" and r.params["target"] == target
                    and r.params["datasize"] == n)
    ids = json.dumps([baseline.run_id, transfer.run_id])
    browser.get(f"{url}/#/compare-runs?runs={urllib.parse.quote(ids)}&experiments={urllib.parse.quote(json.dumps([eid]))}")
    metric = f"eval_acc_{target}"
    wait.until(lambda d: "Comparing 2 Runs" in d.find_element(By.TAG_NAME, "body").text)
    body = browser.find_element(By.TAG_NAME, "body").text
    assert baseline.tags["mlflow.runName"] in body and transfer.tags["mlflow.runName"] in body
    links = wait.until(lambda d: [a for a in d.find_elements(By.TAG_NAME, "a") if a.text.strip() == metric])
    _close_assistant(browser)
    browser.execute_script("arguments[0].scrollIntoView({block: 'center'})", links[0])
    browser.save_screenshot(str(shots / "compare_runs.png"))
    links[0].click()

    # The metric page: both eval accuracy curves against the step.
    wait.until(lambda d: len(d.find_elements(By.CSS_SELECTOR, ".js-plotly-plot .scatterlayer .trace")) >= 2)
    wait.until(lambda d: "(step=" in d.find_element(By.TAG_NAME, "body").text)
    body = browser.find_element(By.TAG_NAME, "body").text
    for run in (baseline, transfer):
        assert f"{run.tags['mlflow.runName']} ({metric})" in body  # the plot's legend
        steps, values = tracker.metric_history(run.run_id, metric)
        assert f"(step={steps[-1]})" in body
    _close_assistant(browser)
    browser.save_screenshot(str(shots / "compare_eval_accuracy.png"))
    assert (shots / "compare_eval_accuracy.png").stat().st_size > 10_000
