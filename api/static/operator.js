// The operator page (`GET /operator`): live alarms from `WS /v1/alarms`, resumed without a gap after
// a dropped connection, drawn on a map, and a target's current state (`GET /v1/targets/{id}`) on a
// click. The DOM-free parts are exported and tested with node against the live API
// (tests/api/test_operator.py); the page wiring at the bottom runs only in a browser.

export const MAX_ROWS = 500; // the table keeps the newest alarms; the rest stay in the capped stream
export const STATUS_EVERY_MS = 5000; // how often the page asks GET /v1/status while connected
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

/** Unix seconds as "YYYY-MM-DD hh:mm:ss.s" UTC (the table's and the details panel's times). */
const utc = (unixSeconds) => new Date(unixSeconds * 1000).toISOString().replace("T", " ").slice(0, 22);

/** One alarm as the table's cells (text only: nothing from the wire is ever parsed as HTML). */
export function alarmCells(alarm) {
  return [
    utc(alarm.t),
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
  constructor({ base, token, targets = "", bbox = "", since = null, makeSocket, onAlarm, onStatus = () => {},
                later = (fn, ms) => setTimeout(fn, ms), cancel = (timer) => clearTimeout(timer) }) {
    Object.assign(this, { base, token, targets, bbox, makeSocket, onAlarm, onStatus, later, cancel });
    // `since`: where an earlier feed of the page stopped (a Disconnect, then Connect): the server
    // replays what came meanwhile, or says gap in its hello
    this.lastId = since;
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
      this.onStatus("connected", { resumedAfter: this.lastId, resumeId: frame.resume_id ?? null });
      if (frame.gap) this.onStatus("gap", { since: frame.since, oldestId: frame.oldest_id });
      // no alarm received yet: resume from the server's mark, or an alarm raised while the
      // connection is down would be missed (there is no id of ours to resume after)
      if (this.lastId == null && frame.resume_id) this.lastId = frame.resume_id;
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
    this.timer = this.later(() => this.start(), delay);
  }

  stop() {
    this.stopped = true;
    this.cancel(this.timer);
    if (this.socket) this.socket.close(1000, "operator closed the page's feed");
    else this.onStatus("stopped", {}); // stopped while waiting to reconnect: no close event will say so
  }
}

// ------------------------------------------------------------------------- map and target view

export const MAP_ALARMS = 200; // the newest alarms drawn on the map
const M_PER_DEG = 111_320; // metres per degree of latitude (and of longitude at the equator)
const MIN_SPAN_M = 200; // one alarm, or alarms on one spot: the map still shows 200 m around them

const unwrap = (dlon) => dlon - 360 * Math.round(dlon / 360); // across the antimeridian

/** Alarms on the map of `view` ({ lon, lat: its centre, metresPerPx }): [{ x, y, alarm }] in px. */
function project(alarms, view, width, height) {
  const kx = M_PER_DEG * Math.cos((view.lat * Math.PI) / 180);
  return alarms.map((alarm) => ({
    x: width / 2 + (unwrap(Number(alarm.lon) - view.lon) * kx) / view.metresPerPx,
    y: height / 2 - ((Number(alarm.lat) - view.lat) * M_PER_DEG) / view.metresPerPx,
    alarm,
  }));
}

/**
 * Where alarms (newest first) fall on a `width` x `height` map in px (y down, north up), with the
 * same metres per px on both axes: a local equirectangular projection around their centre,
 * longitudes unwrapped around the newest alarm (a cluster across the antimeridian stays together),
 * fitted inside `pad` px of margin. With `keep` (the view returned last time) the map stays put
 * while every alarm is still inside it and a fresh fit would not zoom in more than twice: a live
 * map whose scale jumped at every alarm would be hard to read.
 * Returns { points: [{ x, y, alarm }], metresPerPx, view }.
 */
export function mapLayout(alarms, width, height, pad = 16, keep = null) {
  if (!alarms.length) return { points: [], metresPerPx: null, view: null };
  const lon0 = Number(alarms[0].lon);
  const dlons = alarms.map((a) => unwrap(Number(a.lon) - lon0));
  const lats = alarms.map((a) => Number(a.lat));
  const [minLon, maxLon] = [Math.min(...dlons), Math.max(...dlons)];
  const [minLat, maxLat] = [Math.min(...lats), Math.max(...lats)];
  const lat = (minLat + maxLat) / 2;
  const kx = M_PER_DEG * Math.cos((lat * Math.PI) / 180);
  const innerW = Math.max(1, width - 2 * pad);
  const innerH = Math.max(1, height - 2 * pad);
  const fresh = {
    lon: unwrap(lon0 + (minLon + maxLon) / 2),
    lat,
    metresPerPx: Math.max(((maxLon - minLon) * kx) / innerW, ((maxLat - minLat) * M_PER_DEG) / innerH,
                          MIN_SPAN_M / Math.min(innerW, innerH)),
  };
  if (keep && fresh.metresPerPx >= keep.metresPerPx / 2) {
    const kept = project(alarms, keep, width, height);
    const inside = (p) => p.x >= pad / 2 && p.x <= width - pad / 2 && p.y >= pad / 2 && p.y <= height - pad / 2;
    if (kept.every(inside)) return { points: kept, metresPerPx: keep.metresPerPx, view: keep };
  }
  return { points: project(alarms, fresh, width, height), metresPerPx: fresh.metresPerPx, view: fresh };
}

/** The longest round length (1, 2 or 5 x 10^k m) whose bar fits in `maxPx`: { metres, px, label }. */
export function scaleBar(metresPerPx, maxPx = 120) {
  let metres = 1;
  for (let k = -1; k < 8; k += 1) {
    for (const m of [1, 2, 5]) {
      const candidate = m * 10 ** k;
      if (candidate / metresPerPx <= maxPx) metres = candidate;
    }
  }
  const label = metres >= 1000 ? `${metres / 1000} km` : `${metres} m`;
  return { metres, px: metres / metresPerPx, label };
}

/** `GET /v1/targets/{id}` for a page served at `base` (ids may hold '/': escaped, the route takes it). */
export function targetUrl(base, targetId) {
  return new URL(`/v1/targets/${encodeURIComponent(targetId)}`, base).toString();
}

/**
 * What the service knows now about a target: { ok: true, view } or { ok: false, status, reason }
 * (404: no longer tracked, e.g. forgotten after the forget window). The token goes in the
 * Authorization header, never the URL.
 */
export async function fetchTarget(base, token, targetId, fetchImpl = fetch) {
  const answer = await getJson(targetUrl(base, targetId), token, fetchImpl);
  if (answer.ok) return { ok: true, view: answer.body };
  if (!answer.status) return { ...answer, reason: `the service did not answer (${answer.reason})` };
  return answer;
}

/**
 * GET `url` with the token in the Authorization header (never the URL): { ok: true, body } or
 * { ok: false, status, reason } (status 0: no answer; else the server's `detail` when it gave one).
 */
async function getJson(url, token, fetchImpl) {
  let reply;
  try {
    reply = await fetchImpl(url, { headers: { Authorization: `Bearer ${token}` } });
  } catch (error) {
    return { ok: false, status: 0, reason: error.message };
  }
  const body = await reply.json().catch(() => ({}));
  if (reply.ok) return { ok: true, body };
  return { ok: false, status: reply.status, reason: typeof body.detail === "string" ? body.detail : reply.statusText };
}

// what each mode means (`TargetView.mode`): "alarm" outlasts the statistic, which restarts at 0 at
// each alarm, so the panel says so rather than show an alarm beside a statistic near 0 unexplained
const MODE_TEXT = {
  warming: "warming (its first 3.2 s: no prediction error yet)",
  normal: "normal",
  alarm: "alarm (raised in the last seconds; the statistic restarts at 0 at each alarm)",
};

/** A target view as (label, text) rows for the details panel (text only, like the table). */
export function targetRows(view) {
  const rows = [
    ["target", String(view.target_id)],
    ["mode", MODE_TEXT[view.mode] ?? String(view.mode)],
    ["statistic / threshold", `${Number(view.statistic).toFixed(2)} / ${Number(view.threshold).toFixed(2)}`],
    ["errors seen", String(view.n_samples)],
    ["last seen (UTC)", utc(view.t)],
    ["lat, lon", `${Number(view.lat).toFixed(6)}, ${Number(view.lon).toFixed(6)}`],
    ["last alarm (UTC)", view.last_alarm_step === null ? "none" : utc(view.last_alarm_step / 10)],
  ];
  const p = view.prediction;
  if (p) {
    rows.push(["predicted (0.2 s)", `${Number(p.lat).toFixed(6)}, ${Number(p.lon).toFixed(6)}`]);
    rows.push(["σx, σy (m), ρ", `${Number(p.sigma_x_m).toFixed(2)}, ${Number(p.sigma_y_m).toFixed(2)}, ${Number(p.rho).toFixed(2)}`]);
  }
  return rows;
}

// ---------------------------------------------------------------------------------- the page

const SVG_NS = "http://www.w3.org/2000/svg";

/**
 * The service's own state (`GET /v1/status`, token in the header): { ok: true, status } or
 * { ok: false, status: code, reason }.
 */
export async function fetchStatus(base, token, fetchImpl = fetch) {
  const answer = await getJson(new URL("/v1/status", base).toString(), token, fetchImpl);
  return answer.ok ? { ok: true, status: answer.body } : answer;
}

export const LAG_WARN_S = 2; // alarms this late are worth an operator's look

const plural = (n, word) => `${n} ${word}${n === 1 ? "" : "s"}`;

/**
 * The page's line about the service: { text, kind } with kind "ok", "warn" or "err". `since` is the
 * first status of this connection: shed and expired steps are counted from it (the server's counts
 * are totals since its counters began, which would stay on the line for good after one stall).
 */
export function serviceLine(status, since = null) {
  if (!status.redis) return { text: "service: Redis unreachable: no alarms can be raised", kind: "err" };
  if (status.redis_full) {
    return { text: "service: Redis full (over its maxmemory): shares are refused, no alarms can be raised", kind: "err" };
  }
  if (status.layout_conflict) return { text: `service: refusing shares: ${status.layout_conflict}`, kind: "err" };
  const lag = status.lag_s < 1 ? `${Math.round(status.lag_s * 1000)} ms` : `${status.lag_s.toFixed(1)} s`;
  const queue = `behind by ${lag} · ${plural(status.backlog, "step")} queued`;
  // a stalled worker drops out of the alive count within its lease: the lag says how long
  if (status.workers_alive === 0) return { text: `service: no worker alive: no alarms are being raised (${queue})`, kind: "err" };
  const parts = [plural(status.workers_alive, "worker"), queue];
  // a worker of another configuration refuses to start, or stops: a mix lasts a heartbeat at most
  if (status.workers_agree === false) parts.push("the workers run different configurations (see /v1/status)");
  const shed = status.shed_steps - (since ? since.shed_steps : 0);
  const expired = status.expired_steps - (since ? since.expired_steps : 0);
  if (shed > 0) parts.push(`${plural(shed, "step")} shed for lateness since you connected`);
  if (expired > 0) {
    parts.push(`${plural(expired, "step")} seen after ${expired === 1 ? "its" : "their"} data expired since you connected`);
  }
  return { text: `service: ${parts.join(" · ")}`, kind: status.lag_s > LAG_WARN_S ? "warn" : "ok" };
}

/** The line when /v1/status did not answer: the service itself is down (0) or refused the token. */
export function serviceDownLine(answer) {
  if (!answer.status) return { text: `service: not answering (${answer.reason})`, kind: "err" };
  return { text: `service status refused: ${answer.status} ${answer.reason}`, kind: "warn" };
}


/** Filters as the server reads them (whitespace dropped): two equal ones select the same alarms. */
export function cleanFilters({ targets = "", bbox = "" } = {}) {
  const clean = (text) => String(text).replace(/\s+/g, "");
  return { targets: clean(targets), bbox: clean(bbox) };
}

const sameFilters = (a, b) => a !== null && b !== null && a.targets === b.targets && a.bbox === b.bbox;

/**
 * Where a new Connect starts. `shown`: the filters of the alarms on the page (null: none yet);
 * `lastId`: the newest of them. With the same filters it resumes after `lastId`, so the alarms
 * raised while disconnected are replayed (a fresh feed had lost 237 of them in a 10 s disconnect
 * while the page said none is missed); with other filters the page is cleared first (rows of other
 * targets stayed under the new filter). Returns { filters, since, clear }.
 */
export function connectPlan(shown, filters, lastId) {
  const next = cleanFilters(filters);
  const same = sameFilters(shown, next);
  return { filters: next, since: same ? lastId : null, clear: shown !== null && !same };
}

/** The active filter, shown beside the status (what the table and the map are restricted to). */
export function filterLabel({ targets, bbox }) {
  const parts = [];
  if (targets) parts.push(`targets ${targets.split(",").join(", ")}`);
  if (bbox) parts.push(`bbox ${bbox.split(",").join(", ")}`);
  return parts.length ? `filter: ${parts.join(" · ")}` : "filter: none (every alarm)";
}

/** "HH:MM:SS" UTC of an alarm id (`<ms>-<seq>`, a stream id), null for an id that is not one. */
export function idClock(id) {
  const ms = Number(String(id).split("-")[0]);
  return Number.isFinite(ms) && ms > 0 ? new Date(ms).toISOString().slice(11, 19) : null;
}

/** When a gap began: "since HH:MM:SS UTC" (the last alarm received before it), or "after <id>". */
const gapWhen = (sinceId) => (idClock(sinceId) ? `since ${idClock(sinceId)} UTC` : `after ${sinceId}`);

/** The status after a hello with `gap: true`: live again, with a hole the table marks (a separator). */
export function gapLine(sinceId) {
  return `live - some alarms may be missing (${gapWhen(sinceId)})`;
}

export const FRAME_MS = 250; // the table and the map are updated at most this often
export const MAP_HOLD_MAX_MS = 1000; // the longest a pointer on a dot defers the map's redraw
export const TARGET_EVERY_MS = 2000; // how often the details panel reads its target again

/**
 * `work` asked for often (at every alarm, 12-25/s) and done at most once per `everyMs`: redrawing
 * the whole map at every alarm took ~17 ms each, up to 40 % of a core. `hold(true)` defers it
 * (for at most `holdMaxMs` at a time: a held map must not freeze), `hold(false)` does what waited
 * at once; `flush()` does it now whatever holds it. `later(fn, ms)` / `cancel(timer)` are
 * setTimeout / clearTimeout and `now()` ms, injected by the tests.
 */
export class Coalesced {
  constructor(work, { later, cancel, now, everyMs = FRAME_MS, holdMaxMs = Infinity }) {
    Object.assign(this, { work, later, cancel, now, everyMs, holdMaxMs });
    this.dirty = false;
    this.timer = null;
    this.heldSince = null; // ms, while held
  }

  schedule(ms) {
    if (this.timer !== null) this.cancel(this.timer);
    this.timer = this.later(() => this.run(), ms);
  }

  request() {
    this.dirty = true;
    if (this.timer === null) this.schedule(this.everyMs);
  }

  run() {
    this.timer = null;
    if (!this.dirty) return;
    if (this.heldSince !== null) {
      const left = this.heldSince + this.holdMaxMs - this.now();
      if (left > 0) {
        if (Number.isFinite(left)) this.schedule(left);
        return; // an unbounded hold does what waited on hold(false)
      }
      this.heldSince = this.now(); // still held: the next one waits at most holdMaxMs again
    }
    this.flush();
  }

  flush() {
    this.dirty = false;
    if (this.timer !== null) this.cancel(this.timer);
    this.timer = null;
    this.work();
  }

  hold(on) {
    if (on) {
      if (this.heldSince === null) this.heldSince = this.now(); // from dot to dot: the first one counts
      return;
    }
    if (this.heldSince === null) return;
    this.heldSince = null;
    if (this.dirty) this.schedule(0);
  }
}

function svg(doc, name, attributes) {
  const element = doc.createElementNS(SVG_NS, name);
  for (const [key, value] of Object.entries(attributes)) element.setAttribute(key, String(value));
  return element;
}

const TOKEN_KEY = "hvwatch-token";

/**
 * The page's wiring. Exported for the tests, which run it on a small fake DOM
 * (tests/api/operator_dom.mjs) with fake sockets, timers and clock; `now()` is ms.
 */
export function wirePage(doc, win, { now = () => Date.now() } = {}) {
  const $ = (id) => doc.getElementById(id);
  const later = (fn, ms) => win.setTimeout(fn, ms);
  const cancel = (timer) => win.clearTimeout(timer);
  const fetchImpl = (url, init) => win.fetch(url, init); // a bare window.fetch refuses another `this`
  const rows = $("alarms");
  const status = $("status");
  const map = $("map");
  const details = $("details");
  const held = $("held");
  let feed = null;
  let count = 0;
  let unseen = 0; // alarms received while the tab was hidden (in its title)
  let token = "";
  let shown = null; // the filters of the alarms on the page (null: none yet), see connectPlan
  let lastId = null; // the newest alarm received: a Connect with the same filters resumes after it
  const mapAlarms = []; // newest first
  let mapView = null; // kept from draw to draw while the alarms fit (`mapLayout`)
  let pending = []; // received, not yet in the table, oldest first: alarms and { gap } markers
  const baseTitle = doc.title;

  const mapRedraw = new Coalesced(() => drawMap(), { later, cancel, now, holdMaxMs: MAP_HOLD_MAX_MS });
  const rowsUpdate = new Coalesced(() => flushRows(), { later, cancel, now });

  const showTitle = () => { doc.title = unseen ? `(${unseen}) ${baseTitle}` : baseTitle; };
  doc.addEventListener("visibilitychange", () => {
    if (doc.hidden) return;
    unseen = 0;
    showTitle();
  });

  let asked = 0; // the newest reading wins: a slow earlier reply must not overwrite a later one
  let selected = null; // the target the panel shows: its rows and dots are marked
  let targetTimer = null;
  // read again every TARGET_EVERY_MS while selected, stamped with its time: a one-time snapshot
  // went stale with nothing to say so
  const readTarget = async () => {
    const mine = ++asked;
    cancel(targetTimer);
    const targetId = selected;
    const answer = await fetchTarget(win.location.href, token, targetId, fetchImpl);
    if (mine !== asked) return;
    const list = doc.createElement("dl");
    const pairs = answer.ok
      ? targetRows(answer.view)
      : [["target", targetId], ["not available", `${answer.status || ""} ${answer.reason}`.trim()]];
    const every = feed ? `every ${TARGET_EVERY_MS / 1000} s` : "not read again while disconnected";
    pairs.push(["read at (UTC)", `${new Date(now()).toISOString().slice(11, 19)} (${every})`]);
    for (const [label, text] of pairs) {
      const dt = doc.createElement("dt");
      dt.textContent = label;
      const dd = doc.createElement("dd");
      dd.textContent = text;
      list.append(dt, dd);
    }
    details.replaceChildren(list);
    if (feed) targetTimer = later(readTarget, TARGET_EVERY_MS); // Disconnect stops every request
  };
  const stopTargetReads = () => {
    cancel(targetTimer);
    targetTimer = null;
    if (selected !== null) readTarget(); // once more, saying it is the last
  };
  const showTarget = (targetId) => {
    selected = String(targetId);
    for (const tr of rows.children) tr.classList.toggle("selected", tr.dataset.target === selected);
    mapRedraw.flush(); // the selection shows at once
    details.replaceChildren(doc.createTextNode(`asking the service about ${selected}…`));
    readTarget();
  };

  const drawMap = () => {
    const width = Number(map.getAttribute("width"));
    const height = Number(map.getAttribute("height"));
    const { points, metresPerPx, view } = mapLayout(mapAlarms, width, height, 16, mapView);
    mapView = view;
    const shapes = [svg(doc, "rect", { x: 0, y: 0, width, height, fill: "#f7f7f9" })];
    // oldest first, so the newest are drawn on top
    for (let i = points.length - 1; i >= 0; i -= 1) {
      const { x, y, alarm } = points[i];
      const dot = svg(doc, "circle", {
        cx: x.toFixed(1), cy: y.toFixed(1), r: i === 0 ? 6 : 4, "data-target": alarm.target_id,
        fill: i === 0 ? "#d0021b" : "#6b6b73", "fill-opacity": i === 0 ? 1 : Math.max(0.25, 1 - i / points.length),
      });
      if (String(alarm.target_id) === selected) {
        dot.setAttribute("stroke", "#1a56db");
        dot.setAttribute("stroke-width", "2");
      }
      const title = svg(doc, "title", {});
      title.textContent = `${alarm.target_id} · ${alarmCells(alarm)[0]} UTC (click: what the service knows now)`;
      dot.appendChild(title);
      dot.style.cursor = "pointer";
      shapes.push(dot);
    }
    if (metresPerPx) {
      const bar = scaleBar(metresPerPx);
      const [x0, x1, y] = [10, 10 + bar.px, height - 10];
      const ink = { stroke: "#1d1d1f", "stroke-width": 2 };
      shapes.push(svg(doc, "line", { x1: x0, y1: y, x2: x1, y2: y, ...ink }));
      for (const x of [x0, x1]) shapes.push(svg(doc, "line", { x1: x, y1: y - 4, x2: x, y2: y + 1, ...ink }));
      const label = svg(doc, "text", { x: (x0 + x1) / 2, y: y - 6, "font-size": 11, "text-anchor": "middle" });
      label.textContent = bar.label;
      const legend = svg(doc, "text", { x: width - 10, y: 16, "font-size": 11, "text-anchor": "end", fill: "#555" });
      legend.textContent = "north up · newest in red";
      shapes.push(label, legend);
    }
    map.replaceChildren(...shapes);
  };
  // One listener for all the dots (200 per redraw had their own). A redraw replaces every dot:
  // under the pointer it would swallow the click (pressed on one element, released on another)
  // and reset the tooltip, so it waits while the pointer is on a dot, at most MAP_HOLD_MAX_MS (a
  // map that waited while the pointer was anywhere on it froze with 210 alarms untold).
  const dotOf = (event) => (event.target?.closest ? event.target.closest("circle") : null);
  map.addEventListener("click", (event) => {
    const dot = dotOf(event);
    if (dot) showTarget(dot.getAttribute("data-target"));
  });
  map.addEventListener("pointerover", (event) => mapRedraw.hold(dotOf(event) !== null));
  map.addEventListener("pointerleave", () => mapRedraw.hold(false));

  // New rows wait while the pointer or keyboard focus is in the table: inserted on top (~16/s) they
  // moved rows under a click (it opened another row) and pushed a focused row out past MAX_ROWS.
  let pointerInRows = false;
  let focusInRows = false;
  const heldCount = () => pending.filter((item) => !item.gap).length;
  const showHeld = () => {
    const n = rowsUpdate.heldSince === null ? 0 : heldCount();
    held.hidden = n === 0;
    held.textContent = `${plural(n, "new alarm")} held while you are on the table - show`;
  };
  const holdRows = () => {
    rowsUpdate.hold(pointerInRows || focusInRows);
    showHeld();
  };
  rows.addEventListener("pointerenter", () => { pointerInRows = true; holdRows(); });
  rows.addEventListener("pointerleave", () => { pointerInRows = false; holdRows(); });
  rows.addEventListener("focusin", () => { focusInRows = true; holdRows(); });
  rows.addEventListener("focusout", (event) => { focusInRows = rows.contains(event.relatedTarget ?? null); holdRows(); });
  held.addEventListener("click", () => rowsUpdate.flush());

  const rowOf = (item) => {
    const tr = doc.createElement("tr");
    if (item.gap) {
      tr.className = "gap";
      const td = doc.createElement("td");
      td.colSpan = 5;
      td.textContent = `some alarms may be missing here (${gapWhen(item.gap)}): the alarm stream was trimmed `
        + "or restarted while the page was disconnected";
      tr.appendChild(td);
      return tr;
    }
    for (const text of alarmCells(item)) {
      const td = doc.createElement("td");
      td.textContent = text;
      tr.appendChild(td);
    }
    tr.title = `alarm ${item.id}, step ${item.step}, region ${item.region} (click: what the service knows now)`;
    tr.style.cursor = "pointer";
    tr.dataset.target = String(item.target_id);
    tr.classList.toggle("selected", tr.dataset.target === selected);
    tr.tabIndex = 0; // reachable with Tab; Enter or Space opens it like a click
    return tr;
  };
  const flushRows = () => {
    const fresh = pending.map(rowOf).reverse(); // newest first
    pending = [];
    rows.prepend(...fresh);
    while (rows.children.length > MAX_ROWS) rows.removeChild(rows.lastChild);
    showHeld();
  };
  const rowTarget = (event) => (event.target?.closest ? event.target.closest("tr")?.dataset.target : undefined);
  rows.addEventListener("click", (event) => {
    const targetId = rowTarget(event);
    if (targetId !== undefined) showTarget(targetId);
  });
  rows.addEventListener("keydown", (event) => {
    const targetId = rowTarget(event);
    if (targetId === undefined || (event.key !== "Enter" && event.key !== " ")) return;
    event.preventDefault();
    showTarget(targetId);
  });
  const queue = (item) => {
    pending.push(item);
    // more than a table's worth waiting: the older ones would be trimmed on insert anyway
    if (pending.length > MAX_ROWS) pending.splice(0, pending.length - MAX_ROWS);
    rowsUpdate.request();
  };

  $("token").value = win.sessionStorage.getItem(TOKEN_KEY) || "";
  const say = (text, kind = "") => {
    status.textContent = text;
    status.className = kind;
    status.setAttribute("role", kind === "err" ? "alert" : "status"); // errors are announced at once
  };

  // the service's line, every STATUS_EVERY_MS while connected (a stalled worker or Redis shows here
  // before an operator wonders why no alarm came)
  const service = $("service");
  let statusTimer = null;
  let watching = 0; // bumped at every start and stop: a reply to an older watch is dropped
  let baseline = null; // the first status of this watch (shed and expired steps count from it)
  const pollStatus = async () => {
    const mine = watching;
    const answer = await fetchStatus(win.location.href, token, fetchImpl);
    if (mine !== watching || !statusTimer) return; // stopped (or restarted) while it was in flight
    if (answer.ok && !baseline) baseline = answer.status;
    const line = answer.ok ? serviceLine(answer.status, baseline) : serviceDownLine(answer);
    service.textContent = line.text;
    service.className = line.kind;
  };
  const watchService = (on) => {
    watching += 1;
    baseline = null;
    if (statusTimer) win.clearInterval(statusTimer);
    statusTimer = on ? win.setInterval(pollStatus, STATUS_EVERY_MS) : null;
    if (on) pollStatus();
    else {
      service.textContent = "";
      service.className = "";
    }
  };

  const addAlarm = (alarm) => {
    lastId = alarm.id;
    count += 1;
    $("count").textContent = String(count);
    if (doc.hidden) {
      unseen += 1;
      showTitle();
    }
    queue(alarm);
    showHeld();
    mapAlarms.unshift(alarm);
    if (mapAlarms.length > MAP_ALARMS) mapAlarms.length = MAP_ALARMS;
    mapRedraw.request();
  };
  const clearAlarms = () => {
    pending = [];
    rows.replaceChildren();
    mapAlarms.length = 0;
    mapView = null;
    mapRedraw.flush();
    count = 0;
    unseen = 0;
    lastId = null;
    $("count").textContent = "0";
    showTitle();
    showHeld();
  };

  const connected = (on) => {
    $("connect").textContent = on ? "Apply filters" : "Connect";
    $("disconnect").disabled = !on;
  };
  const onStatus = (state, info) => {
    if (state === "connected") {
      win.sessionStorage.setItem(TOKEN_KEY, token); // the server took it: a refused one is not kept
      if (lastId == null && info.resumeId) lastId = info.resumeId; // Connect again resumes from there
      say(info.resumedAfter ? `live (resumed after ${info.resumedAfter})` : "live", "ok");
      if (statusTimer) pollStatus(); // a line from while it was down must not wait for the next poll
    }
    else if (state === "gap") {
      queue({ gap: info.since }); // a separator where the hole is
      say(gapLine(info.since), "ok");
    }
    else if (state === "reconnecting") {
      say(`connection lost (${info.code}); retrying in ${info.delayMs} ms`, "warn");
      if (statusTimer) pollStatus(); // say now whether the service itself is down, not in up to 5 s
    }
    else if (state === "refused") {
      if (info.code === 4401 || info.code === 4403) win.sessionStorage.removeItem(TOKEN_KEY);
      say(`refused by the server (${info.code}: ${info.reason || "see the API docs"})`, "err");
    }
    else say("disconnected");
    if (state === "refused" || state === "stopped") {
      connected(false);
      watchService(false);
    }
  };

  drawMap();
  let feedGeneration = 0;
  const stopFeed = () => {
    feed.stop();
    feed = null;
    feedGeneration += 1; // its close event may come after a new Connect: ignored then
    watchService(false);
  };
  const startFeed = () => {
    const plan = connectPlan(shown, { targets: $("targets").value, bbox: $("bbox").value }, lastId);
    if (plan.clear) clearAlarms();
    shown = plan.filters;
    $("filter").textContent = filterLabel(plan.filters);
    const mine = ++feedGeneration; // only the current feed may write the page
    feed = new AlarmFeed({
      base: win.location.href, token, ...plan.filters, since: plan.since, later, cancel,
      makeSocket: (url, protocols) => new win.WebSocket(url, protocols),
      onAlarm: (alarm) => { if (mine === feedGeneration) addAlarm(alarm); },
      onStatus: (state, info) => { if (mine === feedGeneration) onStatus(state, info); },
    });
    say(plan.since ? `connecting (resuming after ${plan.since})…` : "connecting…");
    connected(true);
    feed.start();
    watchService(true);
    if (selected !== null && targetTimer === null) readTarget(); // its reads resume with the feed
  };
  // Connect, or while connected apply the filters (Enter in a filter field submits: it used to
  // disconnect, the one button toggling); Disconnect is its own button
  $("form").addEventListener("submit", (event) => {
    event.preventDefault();
    const typed = $("token").value.trim();
    if (!typed) return say("a subscriber token is required", "err");
    if (feed && !feed.stopped) {
      const filters = cleanFilters({ targets: $("targets").value, bbox: $("bbox").value });
      if (typed === token && sameFilters(shown, filters)) return; // nothing to apply
      stopFeed();
    }
    token = typed;
    startFeed();
  });
  $("disconnect").addEventListener("click", () => {
    if (feed) stopFeed();
    say("disconnected");
    connected(false);
    stopTargetReads();
  });
}

if (typeof document !== "undefined" && typeof window !== "undefined") wirePage(document, window);
