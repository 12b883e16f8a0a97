"""GET /operator: the live alarm page, served with a strict policy, and its feed logic (the page's
own ES module, run by node against the live API and Redis) resuming without a gap or a duplicate."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import redis
from service_live import SUB_TOKEN, LiveApi, publish

from services.paths import REPO_ROOT

MODULE = REPO_ROOT / "api" / "static" / "operator.js"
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
    head = httpx.head(f"{live_api.url}/operator", timeout=10)
    assert head.status_code == 200 and head.content == b"" and "content-security-policy" in head.headers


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


VIEW = Path(__file__).resolve().parent / "operator_view.mjs"


def _view(request: dict) -> dict:
    out = subprocess.run([*_node(), str(VIEW), MODULE.as_uri(), json.dumps(request)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def _alarm(target: str, lat: float, lon: float) -> dict:
    return {"target_id": target, "lat": lat, "lon": lon, "t": 1765600000.0}


def test_the_map_keeps_metres_equal_on_both_axes_and_north_up() -> None:
    # at 60°N a degree of longitude is half a degree of latitude: 1 km east and 1 km north of "c"
    d_lat = 1000 / 111_320
    d_lon = d_lat / math.cos(math.radians(60 + d_lat / 2))  # around the alarms' middle latitude
    alarms = [_alarm("c", 60.0, 10.0), _alarm("east", 60.0, 10.0 + d_lon),
              _alarm("north", 60.0 + d_lat, 10.0)]
    out = _view({"layout": [alarms, 480, 320]})
    c, east, north = ({p["target_id"]: p for p in out["points"]}[k] for k in ("c", "east", "north"))
    assert east["x"] - c["x"] == pytest.approx(north["y"] * -1 + c["y"], rel=1e-6)  # same px per metre
    assert east["y"] == pytest.approx(c["y"]) and north["x"] == pytest.approx(c["x"])
    assert north["y"] < c["y"]  # north is up
    assert out["metresPerPx"] == pytest.approx(1000 / (320 - 2 * 16), rel=1e-6)  # the height binds
    assert all(16 - 1e-9 <= p["x"] <= 480 - 16 + 1e-9 and 16 - 1e-9 <= p["y"] <= 320 - 16 + 1e-9
               for p in out["points"])


def test_the_map_keeps_a_cluster_across_the_antimeridian_together_and_a_single_alarm_centred() -> None:
    out = _view({"layout": [[_alarm("w", 0.0, 179.9995), _alarm("e", 0.0, -179.9995)], 480, 320]})
    w, e = out["points"]
    # 111 m apart, not 40,000 km
    assert e["x"] - w["x"] == pytest.approx(111.32 / out["metresPerPx"], rel=1e-3)
    one = _view({"layout": [[_alarm("only", 41.8, -72.25)], 480, 320]})
    assert one["points"][0]["x"] == 240 and one["points"][0]["y"] == 160
    assert one["metresPerPx"] == pytest.approx(200 / 288)  # 200 m across the shorter side
    assert _view({"layout": [[], 480, 320]}) == {"metresPerPx": None, "points": [], "view": None}


def test_the_map_keeps_its_view_while_new_alarms_fit_and_refits_when_one_falls_outside() -> None:
    """A live map whose scale jumped at every alarm would be hard to read: the last view stays while
    every alarm is inside it (and a fresh fit would not zoom in more than twice)."""
    first = [_alarm("a", 41.80, -72.250), _alarm("b", 41.80, -72.260)]  # 830 m apart
    before = _view({"layout": [first, 480, 320]})
    inside = [_alarm("c", 41.80, -72.255), *first]
    kept = _view({"layout": [inside, 480, 320, 16, before["view"]]})
    assert kept["view"] == before["view"]
    assert {p["target_id"]: (p["x"], p["y"]) for p in kept["points"]}["a"] == next(
        (p["x"], p["y"]) for p in before["points"] if p["target_id"] == "a")
    outside = [_alarm("far", 41.80, -72.300), *first]
    refit = _view({"layout": [outside, 480, 320, 16, before["view"]]})
    assert refit["metresPerPx"] > before["metresPerPx"] * 4
    assert all(16 - 1e-9 <= p["x"] <= 480 - 16 + 1e-9 for p in refit["points"])
    zoomed_in = [_alarm("d", 41.80, -72.2550), _alarm("e", 41.80, -72.2551)]  # 8 m apart
    closer = _view({"layout": [zoomed_in, 480, 320, 16, before["view"]]})
    assert closer["metresPerPx"] == pytest.approx(200 / 288)  # more than 2x closer: refitted


@pytest.mark.parametrize(("metres_per_px", "metres", "label"), [(5.0, 500, "500 m"), (20.0, 2000, "2 km"),
                                                                (0.3, 20, "20 m")])
def test_the_scale_bar_is_the_longest_round_length_that_fits(metres_per_px: float, metres: int,
                                                             label: str) -> None:
    bar = _view({"scale": [metres_per_px, 120]})
    assert bar["metres"] == metres and bar["label"] == label and bar["px"] <= 120


def test_the_target_panel_says_what_each_mode_means() -> None:
    """An alarm outlasts the statistic (it restarts at 0 at each alarm): the panel says so."""
    view = {"target_id": "t", "statistic": 0.1, "threshold": 6.9, "n_samples": 40, "t": 1765600000.0,
            "lat": 41.8, "lon": -72.25, "last_alarm_step": 17656000000, "prediction": None}
    modes = {mode: dict(_view({"rows": {**view, "mode": mode}}))["mode"]
             for mode in ("warming", "normal", "alarm")}
    assert modes["normal"] == "normal" and modes["warming"].startswith("warming (its first 3.2 s")
    assert modes["alarm"].startswith("alarm (") and "restarts at 0 at each alarm" in modes["alarm"]


def test_the_target_view_reads_get_targets_with_the_token_in_a_header(live_api: LiveApi) -> None:
    from services import keys
    from services.regions import RegionState
    from services.worker import load_models

    settings = live_api.settings
    _, detector = load_models(settings)
    region = keys.region_of(41.8, -72.25, settings.region_deg)
    state = RegionState.empty(detector)
    state.ids, state.det = ["lane/7"], detector.init(1)
    state.last_step, state.first_step, state.last_alarm = (np.array([17656000003]), np.array([17656000000]),
                                                           np.array([-1]))
    state.z_lon, state.z_lat = np.array([-72.25]), np.array([41.8])
    client = redis.Redis.from_url(settings.redis_url)
    partition = keys.partition_of(region, settings.partitions)
    client.hset(keys.region_state(partition, region), mapping={"step": 17656000003,
                                                               "blob": state.to_blob(detector, region)})
    client.zadd(keys.region_index(partition), {region: 17656000003})
    client.set(keys.target_region(partition, "lane/7"), region)  # its index entry, as a commit writes it
    base = f"{live_api.url}/operator"
    found = _view({"target": [base, SUB_TOKEN, "lane/7"]})
    assert found["ok"] and found["view"]["target_id"] == "lane/7" and found["view"]["region"] == region
    assert found["url"].endswith("/v1/targets/lane%2F7") and SUB_TOKEN not in found["url"]
    assert ["target", "lane/7"] in found["rows"] and ["last alarm (UTC)", "none"] in found["rows"]
    missing = _view({"target": [base, SUB_TOKEN, "nobody"]})
    assert missing == {"ok": False, "status": 404, "url": missing["url"],
                       "reason": "target 'nobody' is not tracked in any active region"}
    refused = _view({"target": [base, "wrong", "lane/7"]})
    assert not refused["ok"] and refused["status"] == 403


def test_the_page_shows_whether_alarms_are_timely(live_api: LiveApi, worker_thread) -> None:
    """The status line: GET /v1/status (subscriber token, in the header) read by the page's module
    against the live API with a worker, and its wording and alarm level for the states that matter."""
    base = f"{live_api.url}/operator"
    deadline = time.monotonic() + 15
    while (answer := _view({"status": [base, SUB_TOKEN]}))["status"]["workers_alive"] < 1:
        assert time.monotonic() < deadline, answer
        time.sleep(0.2)
    assert answer["ok"] and answer["status"]["redis"] is True and answer["line"]["kind"] == "ok"
    assert answer["line"]["text"].startswith("service: 1 worker · behind by ")
    assert _view({"status": [base, "wrong"]})["status"] == 403
    ok = {"redis": True, "workers_alive": 2, "lag_s": 0.042, "backlog": 3, "shed_steps": 0,
          "expired_steps": 0, "alarms_retained": 10}
    expected = {"text": "service: 2 workers · behind by 42 ms · 3 steps queued", "kind": "ok"}
    assert _view({"line": [ok]}) == expected
    one = _view({"line": [{**ok, "workers_alive": 1, "backlog": 1}]})["text"]
    assert one == "service: 1 worker · behind by 42 ms · 1 step queued"
    # shed and expired steps count from the connection's first status (the server's are totals)
    late = _view({"line": [{**ok, "lag_s": 7.25, "shed_steps": 140, "expired_steps": 5},
                           {**ok, "shed_steps": 100, "expired_steps": 5}]})
    assert late == {"kind": "warn", "text": "service: 2 workers · behind by 7.3 s · 3 steps queued · "
                                            "40 steps shed for lateness since you connected"}
    # found in the browser: a stalled worker leaves the alive count within its lease, and the red
    # line hid how far behind the service was
    stalled = _view({"line": [{**ok, "workers_alive": 0, "lag_s": 15.0, "backlog": 150}]})
    assert stalled == {"kind": "err", "text": "service: no worker alive: no alarms are being raised "
                                              "(behind by 15.0 s · 150 steps queued)"}
    assert _view({"line": [{**ok, "redis": False}]})["text"].startswith("service: Redis unreachable")
    full = _view({"line": [{**ok, "redis_full": True}]})  # /v1/status says so since e48c0de
    assert full["kind"] == "err" and full["text"].startswith("service: Redis full (over its maxmemory)")
    one_expired = _view({"line": [{**ok, "expired_steps": 6}, {**ok, "expired_steps": 5}]})["text"]
    assert one_expired.endswith("· 1 step seen after its data expired since you connected")
    # what the processes on Redis must agree on (`services.deployment`): red, and said
    conflict = _view({"line": [{**ok, "layout_conflict": "another layout (HVWATCH_REGION_DEG ...)"}]})
    assert conflict == {"kind": "err",
                        "text": "service: refusing shares: another layout (HVWATCH_REGION_DEG ...)"}
    mixed = _view({"line": [{**ok, "workers_agree": False}]})["text"]
    assert mixed.endswith("· the workers run different configurations (see /v1/status)")
    down = _view({"down": {"ok": False, "status": 0, "reason": "Failed to fetch"}})
    assert down == {"text": "service: not answering (Failed to fetch)", "kind": "err"}
    assert _view({"down": {"ok": False, "status": 403, "reason": "no"}})["kind"] == "warn"


def test_a_feed_stopped_while_waiting_to_reconnect_says_so() -> None:
    """Found in the browser: Disconnect during a reconnect wait left "retrying in 10000 ms" for good
    (no socket to close, so no "stopped" came)."""
    out = _view({"stopWhileWaiting": True})
    assert out == {"statuses": ["reconnecting", "stopped"], "stopped": True}


PAGE = Path(__file__).resolve().parent / "operator_page.mjs"
HTML = REPO_ROOT / "api" / "static" / "operator.html"


def ID(offset_ms: int) -> str:  # noqa: N802 (read as a constant): the driver's alarm n is ID(n * 100)
    return f"{1_765_600_000_000 + offset_ms}-0"


def _page(scenario: str) -> dict:
    """The page itself (operator.html wired by operator.js) played on operator_dom.mjs' fake browser."""
    out = subprocess.run([*_node(), str(PAGE), MODULE.as_uri(), str(HTML), scenario],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_connect_after_a_disconnect_resumes_and_other_filters_start_afresh() -> None:
    """Found in a browser: Disconnect then Connect lost the 237 alarms raised meanwhile (a fresh
    feed, no `since`) while the page said none is missed; a changed filter left 353 of 356 rows of
    other targets; Enter in a filter field while connected disconnected."""
    out = _page("resume")
    assert out["disconnected"]["closed"] == 1000 and out["disconnected"]["connect"] == "Connect"
    assert out["reconnecting"]["url"].endswith(f"/v1/alarms?since={ID(300)}")  # the last id received
    assert out["resumed"]["table"] == [ID(500), ID(400), ID(300), ID(200), ID(100)]
    assert out["resumed"]["count"] == "5" and out["resumed"]["status"] == f"live (resumed after {ID(300)})"
    unchanged = out["unchanged"]  # Enter with the same filters: still connected, no new socket
    assert unchanged["sockets"] == 2 and unchanged["closed"] is None
    assert unchanged["status"].startswith("live")
    applied = out["applied"]  # other filters: the old feed closed, the page cleared, the filter shown
    assert applied["closed"] == 1000 and applied["url"].endswith("/v1/alarms?targets=b%2Cc")  # no since
    assert applied["table"] == [] and applied["count"] == "0" and applied["filter"] == "filter: targets b, c"
    assert applied["connect"] == "Apply filters" and applied["disconnectDisabled"] is False
    filtered = out["filtered"]  # the old feed's late frame is not shown
    assert filtered["table"] == [ID(600)] and filtered["count"] == "1" and filtered["dots"] == ["b"]
    assert out["live"]["filter"] == "filter: none (every alarm)"


def test_a_page_that_got_no_alarm_yet_resumes_from_the_hellos_resume_id() -> None:
    """With no alarm received there was no id to resume after, so those raised while the page was
    disconnected (dropped, or Disconnect then Connect) were missed: the hello's `resume_id` is one."""
    out = _page("resumeQuiet")
    assert out["reconnectUrl"].endswith(f"/v1/alarms?since={ID(700)}")
    assert out["connectUrl"].endswith(f"/v1/alarms?since={ID(700)}")


def test_a_token_is_kept_only_once_the_server_took_it_and_disconnect_needs_none() -> None:
    out = _page("token")
    assert out["form"] == {"novalidate": True, "required": False}  # `required` blocked Disconnect
    assert out["beforeRefusal"] is None and out["refused"]["stored"] is None
    assert out["refused"]["kind"] == "err" and out["refused"]["role"] == "alert"
    assert out["refused"]["connect"] == "Connect" and out["refused"]["disconnectDisabled"] is True
    assert out["beforeHello"] is None and out["accepted"]["stored"] == "good"  # on the first hello
    assert out["accepted"]["role"] == "status"
    assert out["disconnected"]["closed"] == 1000 and out["disconnected"]["status"] == "disconnected"


def test_the_map_and_table_are_updated_at_most_every_frame() -> None:
    """Found in a browser: the whole map was redrawn at every alarm (~17 ms each, up to 40 % of a
    core at 12-25 alarms/s, long tasks up to 102 ms)."""
    out = _page("coalesce")
    assert out["burst"] == {"mapDraws": 0, "rows": 0, "count": "100"}  # counted at once, drawn later
    assert out["afterFrame"] == {"mapDraws": 1, "rows": 100, "newest": ID(10000)}
    # 50 alarms over 2 s: one redraw per 250 ms frame, not 50
    assert out["steady"]["mapDraws"] <= 9 and out["steady"]["rows"] == 150 and out["steady"]["dots"] == 150


def test_the_map_waits_only_while_the_pointer_is_on_a_dot_and_at_most_a_second() -> None:
    """Found in a browser: the map froze while the pointer rested anywhere on it (210 alarms)."""
    # dots after: the first alarm, 0.3 s and 1.1 s on a dot, 0.3 s and 1.1 s after the next
    # alarm, on the background, after leaving the map
    assert _page("mapHold")["draws"] == [1, 1, 2, 2, 3, 4, 5]


def test_rows_wait_while_the_pointer_or_focus_is_on_the_table() -> None:
    """Found in a browser: rows inserted on top (~16/s) moved under a click, which opened another
    row, and pushed a focused row out past 500."""
    out = _page("rowsHold")
    assert out["pointerIn"]["table"] == [ID(200), ID(100)] and out["pointerIn"]["count"] == "7"
    assert out["pointerIn"]["held"] == "5 new alarms held while you are on the table - show"
    assert out["pointerOut"] == {"table": [ID(n * 100) for n in range(7, 0, -1)], "held": None}
    focus = out["focusIn"]
    assert focus["focusedStays"] and focus["rows"] == 500 and focus["top"] == ID(60000)
    assert focus["held"].startswith("10 new alarms")
    assert out["focusMoved"]["top"] == ID(60000)  # Tab to another row: still held
    assert out["shown"] == {"top": ID(61000), "rows": 500, "held": None}


def test_a_gap_is_said_and_marked_in_the_table() -> None:
    """Found in a browser: after a hello with gap the status stayed amber for good and nothing
    marked the hole in the table."""
    gap = _page("gap")["gap"]
    assert gap["status"] == "live - some alarms may be missing (since 04:26:40 UTC)"  # ID(200)'s time
    assert gap["table"] == [ID(1000), "gap", ID(200), ID(100)]
    assert gap["separator"].startswith("some alarms may be missing here (since 04:26:40 UTC)")


def test_the_target_panel_is_read_again_every_two_seconds_with_its_time() -> None:
    """Found in a browser: the panel was a one-time snapshot, with no time, never refreshed."""
    out = _page("target")
    assert out["first"]["reads"] == 1 and "read at (UTC)04:26:40 (every 2 s)" in out["first"]["panel"]
    assert out["second"]["reads"] == 2 and "read at (UTC)04:26:42" in out["second"]["panel"]
    assert out["third"]["reads"] == 3
    assert out["dot"] == {"reads": 4, "selected": True}
    # Disconnect stops the reads (they had gone on every 2 s for good); Connect resumes them
    disconnected = out["disconnected"]
    assert disconnected["reads"] == 0 and "not read again while disconnected" in disconnected["panel"]
    assert out["reconnected"]["reads"] == 2 and "(every 2 s)" in out["reconnected"]["panel"]


def test_a_hidden_tab_counts_new_alarms_in_its_title_and_the_status_is_announced() -> None:
    out = _page("title")
    assert out["titles"] == ["hvwatch · live alarms", "(3) hvwatch · live alarms", "hvwatch · live alarms"]
    assert out["roles"] == {"status": "status", "live": "polite", "service": "status"}
    assert out["countLine"] == "alarms received: 4 (table: newest 500)"


def test_a_feed_started_after_the_last_id_received_gets_what_came_meanwhile(live_api: LiveApi) -> None:
    """The page's Connect after a Disconnect (same filters) starts its feed with `since`: the
    alarms raised while it was disconnected are replayed by the live server, then live ones."""
    url = live_api.settings.redis_url
    before = publish(url, 1, target="seen")  # the last alarm the page received
    missed = publish(url, 3, target="missed")  # while disconnected
    proc = subprocess.Popen([*_node(), str(DRIVER), MODULE.as_uri(), f"{live_api.url}/operator", SUB_TOKEN,
                             "since", "5", before[0]], stdout=subprocess.PIPE, text=True)
    live: list[str] = []
    try:
        for event in _events(proc):
            if "url" in event:
                assert event["url"].endswith(f"since={before[0]}")
            if event.get("status") == "connected":
                assert event["resumedAfter"] == before[0]
                live += publish(url, 2, target="live")
            if "done" in event:
                received = event["done"]
                break
    finally:
        proc.kill()
    assert received == missed + live
