// The operator page (`GET /operator`): live alarms from `WS /v1/alarms`, resumed without a gap after
// a dropped connection. The DOM-free parts are exported and tested with node against the live API
// (tests/api/test_operator.py); the page wiring at the bottom runs only in a browser.

export const MAX_ROWS = 500; // the table keeps the newest alarms; the rest stay in the capped stream
export const PERMANENT_CLOSE_CODES = new Set([4401, 4403, 1008]); // no token, wrong token, bad filter
const RETRY_MS = [500, 1000, 2000, 5000, 10000];
export const SUBPROTOCOL = "hvwatch.v1";
const PROTOCOL_TOKEN = /^[!#$%&'*+\-.^_`|~0-9A-Za-z]+$/; // what a subprotocol may hold (RFC 7230 token)

/**
 * The subprotocols that carry the token (`hvwatch.v1`, `bearer.<token>`): it then stays out of the
 * URL, so out of access logs and proxies' logs. null for a token no subprotocol can hold.
 */
export function socketProtocols(token) {
  return PROTOCOL_TOKEN.test(token) ? [SUBPROTOCOL, `bearer.${token}`] : null;
}

/** The alarms WebSocket URL for a page served at `base`, with the filters and resume point (and the
 * token only when no subprotocol can carry it). */
export function alarmsUrl(base, token, { targets = "", bbox = "", since = null } = {}) {
  const url = new URL("/v1/alarms", base);
  url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
  if (!socketProtocols(token)) url.searchParams.set("token", token);
  const clean = (text) => text.replace(/\s+/g, "");
  if (clean(targets)) url.searchParams.set("targets", clean(targets));
  if (clean(bbox)) url.searchParams.set("bbox", clean(bbox));
  if (since) url.searchParams.set("since", since);
  return url.toString();
}

/** One alarm as the table's cells (text only: nothing from the wire is ever parsed as HTML). */
export function alarmCells(alarm) {
  const time = new Date(alarm.t * 1000).toISOString().replace("T", " ").slice(0, 22);
  return [
    time,
    String(alarm.target_id),
    `${Number(alarm.lat).toFixed(6)}, ${Number(alarm.lon).toFixed(6)}`,
    `${Number(alarm.statistic).toFixed(2)} / ${Number(alarm.threshold).toFixed(2)}`,
    `${alarm.detector} · ${alarm.predictor}`,
  ];
}

/**
 * A subscription that survives disconnects: after a drop it reconnects with `since` = the last
 * alarm id it delivered, so the server replays what was missed and nothing comes twice. It stops on
 * the close codes that retrying cannot fix (auth, filters). `makeSocket(url, protocols)` returns a
 * WebSocket.
 */
export class AlarmFeed {
  constructor({ base, token, targets = "", bbox = "", makeSocket, onAlarm, onStatus = () => {} }) {
    Object.assign(this, { base, token, targets, bbox, makeSocket, onAlarm, onStatus });
    this.lastId = null;
    this.seen = new Set(); // ids delivered, a guard should a replay overlap (bounded below)
    this.attempt = 0;
    this.stopped = false;
    this.socket = null;
    this.timer = null;
  }

  url() {
    return alarmsUrl(this.base, this.token, { targets: this.targets, bbox: this.bbox, since: this.lastId });
  }

  start() {
    this.stopped = false;
    const socket = this.makeSocket(this.url(), socketProtocols(this.token) ?? undefined);
    this.socket = socket;
    // "connected" on the server's hello, not on open: the server subscribes between the two, and
    // an alarm raised in that moment would be neither replayed (no `since` yet) nor sent live
    socket.onmessage = (event) => this.receive(JSON.parse(event.data));
    socket.onclose = (event) => this.closed(event.code, event.reason);
  }

  receive(frame) {
    if (frame.type === "hello") {
      this.attempt = 0;
      this.onStatus("connected", { resumedAfter: this.lastId });
      if (frame.gap) this.onStatus("gap", { since: frame.since, oldestId: frame.oldest_id });
      return;
    }
    if (frame.type !== "alarm" || this.seen.has(frame.id)) return;
    this.seen.add(frame.id);
    if (this.seen.size > 4 * MAX_ROWS) this.seen = new Set([...this.seen].slice(-2 * MAX_ROWS));
    this.lastId = frame.id;
    this.onAlarm(frame);
  }

  closed(code, reason) {
    this.socket = null;
    if (this.stopped) return this.onStatus("stopped", { code });
    if (PERMANENT_CLOSE_CODES.has(code)) {
      this.stopped = true; // retrying cannot fix a token or a filter
      return this.onStatus("refused", { code, reason });
    }
    const delay = RETRY_MS[Math.min(this.attempt, RETRY_MS.length - 1)];
    this.attempt += 1;
    this.onStatus("reconnecting", { code, reason, delayMs: delay });
    this.timer = setTimeout(() => this.start(), delay);
  }

  stop() {
    this.stopped = true;
    clearTimeout(this.timer);
    if (this.socket) this.socket.close(1000, "operator closed the page's feed");
  }
}

// ---------------------------------------------------------------------------------- the page

function wirePage(doc, win) {
  const $ = (id) => doc.getElementById(id);
  const rows = $("alarms");
  const status = $("status");
  let feed = null;
  let count = 0;

  $("token").value = win.sessionStorage.getItem("hvwatch-token") || "";
  const say = (text, kind = "") => {
    status.textContent = text;
    status.className = kind;
  };

  const addAlarm = (alarm) => {
    const tr = doc.createElement("tr");
    for (const text of alarmCells(alarm)) {
      const td = doc.createElement("td");
      td.textContent = text;
      tr.appendChild(td);
    }
    tr.title = `alarm ${alarm.id}, step ${alarm.step}, region ${alarm.region}`;
    rows.insertBefore(tr, rows.firstChild);
    while (rows.children.length > MAX_ROWS) rows.removeChild(rows.lastChild);
    count += 1;
    $("count").textContent = String(count);
  };

  const onStatus = (state, info) => {
    if (state === "connected") say(info.resumedAfter ? `live (resumed after ${info.resumedAfter})` : "live", "ok");
    else if (state === "gap") say("some alarms expired from the capped stream while disconnected", "warn");
    else if (state === "reconnecting") say(`connection lost (${info.code}); retrying in ${info.delayMs} ms`, "warn");
    else if (state === "refused") say(`refused by the server (${info.code}: ${info.reason || "see the API docs"})`, "err");
    else say("disconnected");
    $("connect").textContent = state === "refused" || state === "stopped" ? "Connect" : "Disconnect";
  };

  $("form").addEventListener("submit", (event) => {
    event.preventDefault();
    if (feed && !feed.stopped) {
      feed.stop();
      feed = null;
      $("connect").textContent = "Connect";
      return;
    }
    const token = $("token").value.trim();
    if (!token) return say("a subscriber token is required", "err");
    win.sessionStorage.setItem("hvwatch-token", token);
    feed = new AlarmFeed({
      base: win.location.href, token, targets: $("targets").value, bbox: $("bbox").value,
      makeSocket: (url, protocols) => new win.WebSocket(url, protocols), onAlarm: addAlarm, onStatus,
    });
    say("connecting…");
    $("connect").textContent = "Disconnect";
    feed.start();
  });
}

if (typeof document !== "undefined" && typeof window !== "undefined") wirePage(document, window);
