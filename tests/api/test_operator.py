"""GET /operator: the live alarm page, served with a strict policy, and its feed logic (the page's
own ES module, run by node against the live API and Redis) resuming without a gap or a duplicate."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import httpx
import pytest
from service_live import SUB_TOKEN, LiveApi, publish

MODULE = Path(__file__).resolve().parents[2] / "api" / "static" / "operator.js"
DRIVER = Path(__file__).resolve().parent / "operator_feed.mjs"


def test_the_page_and_its_script_are_served_with_a_strict_policy(live_api: LiveApi) -> None:
    page = httpx.get(f"{live_api.url}/operator", timeout=10)
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert '<script type="module" src="/operator/operator.js">' in page.text
    csp = page.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "default-src 'none'" in csp
    script = httpx.get(f"{live_api.url}/operator/operator.js", timeout=10)
    assert script.status_code == 200 and script.headers["content-type"].startswith("text/javascript")
    assert script.text == MODULE.read_text()
    assert "innerHTML" not in script.text  # alarm fields are only ever written as text
    assert "/operator" not in httpx.get(f"{live_api.url}/openapi.json", timeout=10).text


def _node() -> list[str]:
    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed: the page's module cannot be run here")
    flag = subprocess.run([node, "--experimental-websocket", "-e", "0"], capture_output=True)
    command = [node, "--experimental-websocket"] if flag.returncode == 0 else [node]
    probe = subprocess.run([*command, "-e", "process.exit(typeof WebSocket === 'function' ? 0 : 1)"])
    if probe.returncode != 0:
        pytest.skip("this node has no WebSocket client")
    return command


def _events(proc: subprocess.Popen):
    for line in proc.stdout:
        yield json.loads(line)


def test_the_page_feed_resumes_after_a_drop_without_gap_or_duplicate(live_api: LiveApi) -> None:
    url = live_api.settings.redis_url
    proc = subprocess.Popen([*_node(), str(DRIVER), MODULE.as_uri(), f"{live_api.url}/operator", SUB_TOKEN,
                             "resume", "8"], stdout=subprocess.PIPE, text=True)
    published: list[str] = []
    statuses: list[dict] = []
    sockets: list[dict] = []
    try:
        for event in _events(proc):
            if "url" in event:
                sockets.append(event)
            if "status" in event:
                statuses.append(event)
                connects = sum(s["status"] == "connected" for s in statuses)
                if event["status"] == "connected" and connects == 1:
                    published += publish(url, 3, target="live-1")   # delivered live
                elif event["status"] == "reconnecting":
                    published += publish(url, 3, target="missed")   # while the page is away
                elif event["status"] == "connected" and connects == 2:
                    assert event["resumedAfter"] == published[2]
                    published += publish(url, 2, target="live-2")   # live again
            if "done" in event:
                received = event["done"]
                break
    finally:
        proc.kill()
    assert received == published  # every alarm once, in order, the missed ones replayed
    assert [s["status"] for s in statuses][:3] == ["connected", "reconnecting", "connected"]
    assert statuses[1]["code"] == 4000
    # the token rides as a subprotocol, never in the URL (access logs, proxies)
    assert len(sockets) == 2 and all("token" not in sk["url"] for sk in sockets)
    assert all(sk["protocols"] == ["hvwatch.v1", f"bearer.{SUB_TOKEN}"] for sk in sockets)


def test_the_page_feed_stops_on_a_refused_token(live_api: LiveApi) -> None:
    out = subprocess.run([*_node(), str(DRIVER), MODULE.as_uri(), f"{live_api.url}/operator", "wrong",
                          "once", "0"], capture_output=True, text=True, timeout=60)
    events = [json.loads(line) for line in out.stdout.splitlines()]
    refused = [e for e in events if e.get("status") == "refused"]
    assert refused and refused[0]["code"] == 4403
    assert not any(e.get("status") == "reconnecting" for e in events)  # no retry loop on a bad token
