"""The pages on a service with API keys: the key typed into the dashboard's field is kept
in the browser's storage and sent with every call, the dashboard's and the viewer's."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys

from tests.live_service import MESHES, Service
from tests.web.conftest import page_state, wait_for, wait_viewer

pytestmark = pytest.mark.browser


def add_key(data: Path, name: str, scopes: str) -> str:
    done = subprocess.run(
        [sys.executable, "-m", "svdag.cli", "keys", "--data", str(data), "add", name,
         "--scopes", scopes],
        capture_output=True, text=True, timeout=120, check=True,
    )  # fmt: skip
    return done.stdout.strip()


@pytest.fixture(scope="module")
def keyed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Service, str, str]]:
    """A service with keys and no public docs, one worker, and a DAG built with a key."""
    data = tmp_path_factory.mktemp("keyed") / "data"
    key = add_key(data, "alice", "read,build")
    svc = Service(data, {"SVDAG_PUBLIC_DOCS": "false"})
    try:
        svc.start_api(workers=1)
        mesh = MESHES / "suzanne.obj"
        r = svc.http.post(
            "/build",
            files={"mesh": (mesh.name, mesh.read_bytes())},
            data={"depth": "6"},
            headers={"Authorization": f"Bearer {key}"},
        )
        assert r.status_code in (200, 202), r.text
        dag_id = r.json()["id"]
        svc.http.headers["Authorization"] = f"Bearer {key}"
        assert svc.wait_job(dag_id)["status"] == "done"
        yield svc, key, dag_id
    finally:
        svc.close()


def test_the_dashboard_and_viewer_send_the_key(
    keyed: tuple[Service, str, str], browser: Any
) -> None:
    svc, key, dag_id = keyed
    browser.get(svc.url + "/")
    browser.execute_script("localStorage.clear();")
    browser.get(svc.url + "/")
    wait_for(browser, lambda d: page_state(d)["state"] == "ready", "the dashboard")
    message = browser.find_element(By.ID, "dags-message")
    assert "API key" in message.text  # the service's 401, shown
    field = browser.find_element(By.ID, "key")
    field.send_keys(key, Keys.TAB)  # the change event
    card = wait_for(browser, lambda d: d.find_elements(By.ID, f"dag-{dag_id}"), "the DAG")[0]
    wait_for(
        browser,
        lambda d: d.execute_script(
            "const i = arguments[0].querySelector('img'); return i.complete && i.naturalWidth;",
            card,
        ),
        "its thumbnail, fetched with the key",
    )
    assert browser.execute_script("return localStorage.getItem('svdag.key');") == key
    browser.get(f"{svc.url}/view/{dag_id}?width=64&height=48")
    state = wait_viewer(browser)
    assert state["state"] == "ready", state
