// Plays the operator page (operator.html wired by operator.js `wirePage`) on the fake browser of
// operator_dom.mjs, for tests/api/test_operator.py. Usage:
//   node operator_page.mjs MODULE_URL HTML_PATH SCENARIO
// Each scenario (below) drives the page as an operator and the server would, and prints one JSON
// line of what the page showed at each point; the Python test asserts on it.
import { openPage } from "./operator_dom.mjs";

const [moduleUrl, htmlPath, scenario] = process.argv.slice(2);
const T0_MS = 1_765_600_000_000;
const alarmId = (n) => `${T0_MS + n * 100}-0`;
const alarm = (n, target = "a") => ({
  type: "alarm", id: alarmId(n), t: (T0_MS + n * 100) / 1000, target_id: target, lat: 41.8 + n * 1e-5,
  lon: -72.25, statistic: 7.5, threshold: 6.9, detector: "cusum", predictor: "cv", step: n, region: "r1",
});
const hello = (socket, extra = {}) => socket.server({ type: "hello", since: null, oldest_id: null, gap: false, ...extra });

const targetView = {
  target_id: "a", mode: "alarm", statistic: 0.4, threshold: 6.9, n_samples: 80, t: T0_MS / 1000,
  lat: 41.8, lon: -72.25, last_alarm_step: 17656000000, prediction: null, region: "r1",
};
const p = await openPage({ moduleUrl, htmlPath, targets: { a: targetView } });
const { $ } = p;
const submit = (fields = {}) => {
  for (const [id, value] of Object.entries(fields)) $(id).value = value;
  return $("form").dispatch("submit");
};
/** The table, top down: an alarm's id, or "gap" for a separator row. */
const table = () => $("alarms").children.map((tr) => (tr.classList.contains("gap") ? "gap" : tr.title.split(",")[0].slice(6)));
const mapDraws = () => p.doc.replaced.get($("map")) ?? 0;
const dots = () => $("map").children.filter((n) => n.localName === "circle");
const shows = () => ({
  status: $("status").textContent, kind: $("status").className, filter: $("filter").textContent,
  count: $("count").textContent, table: table(), connect: $("connect").textContent,
  disconnectDisabled: $("disconnect").disabled, sockets: p.sockets.length,
});
const out = {};

if (scenario === "resume") {
  submit({ token: "tok" });
  const [first] = p.sockets;
  hello(first);
  for (const n of [1, 2, 3]) first.server(alarm(n));
  p.advance(300);
  out.live = shows();
  $("disconnect").dispatch("click");
  out.disconnected = { ...shows(), closed: first.closed };
  submit(); // Connect again, the same filters: alarms 4 and 5 came meanwhile
  const second = p.sockets[1];
  out.reconnecting = { ...shows(), url: second.url };
  hello(second, { since: alarmId(3), oldest_id: alarmId(1) });
  for (const n of [4, 5]) second.server(alarm(n));
  p.advance(300);
  out.resumed = shows();
  // Enter in a filter field while connected submits the form: unchanged filters, nothing to do
  submit({ targets: "  " });
  out.unchanged = { ...shows(), closed: second.closed };
  submit({ targets: "b, c" }); // other filters: applied, afresh
  const third = p.sockets[2];
  out.applied = { ...shows(), url: third.url, closed: second.closed };
  hello(third);
  third.server(alarm(6, "b"));
  second.server(alarm(7)); // the old feed's late frame
  p.advance(300);
  out.filtered = { ...shows(), dots: dots().map((d) => d.getAttribute("data-target")) };
} else if (scenario === "resumeQuiet") {
  // no alarm before a Disconnect: the next Connect resumes from the hello's resume_id
  submit({ token: "tok" });
  const [first] = p.sockets;
  hello(first, { resume_id: alarmId(7) });
  first.close(1006); // a drop before any alarm: the feed's own reconnect
  p.advance(600);
  out.reconnectUrl = p.sockets[1].url;
  hello(p.sockets[1], { since: alarmId(7), resume_id: alarmId(7) });
  $("disconnect").dispatch("click");
  submit();
  out.connectUrl = p.sockets[2].url;
} else if (scenario === "token") {
  out.form = { novalidate: $("form").hasAttribute("novalidate"), required: $("token").hasAttribute("required") };
  submit({ token: "wrong" });
  out.beforeRefusal = p.storage.get("hvwatch-token") ?? null;
  p.sockets[0].drop(4403, "not a subscriber token");
  out.refused = { ...shows(), stored: p.storage.get("hvwatch-token") ?? null, role: $("status").getAttribute("role") };
  submit({ token: "good" });
  out.beforeHello = p.storage.get("hvwatch-token") ?? null;
  hello(p.sockets[1]);
  out.accepted = { ...shows(), stored: p.storage.get("hvwatch-token") ?? null, role: $("status").getAttribute("role") };
  $("token").value = ""; // the field emptied, Disconnect still works
  $("disconnect").dispatch("click");
  out.disconnected = { ...shows(), closed: p.sockets[1].closed };
} else if (scenario === "coalesce") {
  submit({ token: "tok" });
  hello(p.sockets[0]);
  const initial = mapDraws();
  for (let n = 1; n <= 100; n += 1) p.sockets[0].server(alarm(n, `t${n % 7}`));
  out.burst = { mapDraws: mapDraws() - initial, rows: table().length, count: $("count").textContent };
  p.advance(250);
  out.afterFrame = { mapDraws: mapDraws() - initial, rows: table().length, newest: table()[0] };
  const before = mapDraws();
  for (let n = 101; n <= 150; n += 1) { // 25 alarms/s for 2 s
    p.sockets[0].server(alarm(n));
    p.advance(40);
  }
  p.advance(250);
  out.steady = { mapDraws: mapDraws() - before, rows: table().length, dots: dots().length };
} else if (scenario === "mapHold") {
  submit({ token: "tok" });
  hello(p.sockets[0]);
  p.sockets[0].server(alarm(1));
  p.advance(300);
  const draws = [dots().length];
  dots()[0].dispatch("pointerover"); // the pointer rests on a dot
  p.sockets[0].server(alarm(2));
  p.advance(300);
  draws.push(dots().length); // held
  p.advance(800);
  draws.push(dots().length); // 1.1 s: drawn all the same
  p.sockets[0].server(alarm(3));
  p.advance(300);
  draws.push(dots().length); // still on a dot: held again, at most 1 s
  p.advance(800);
  draws.push(dots().length);
  $("map").children[0].dispatch("pointerover"); // the background: nothing to swallow
  p.sockets[0].server(alarm(4));
  p.advance(250);
  draws.push(dots().length);
  dots()[0].dispatch("pointerover");
  p.sockets[0].server(alarm(5));
  p.advance(100);
  $("map").dispatch("pointerleave");
  p.advance(0);
  draws.push(dots().length); // left the map: drawn at once
  out.draws = draws;
} else if (scenario === "rowsHold") {
  submit({ token: "tok" });
  hello(p.sockets[0]);
  for (const n of [1, 2]) p.sockets[0].server(alarm(n));
  p.advance(300);
  const tbody = $("alarms");
  tbody.dispatch("pointerenter");
  for (const n of [3, 4, 5, 6, 7]) p.sockets[0].server(alarm(n));
  p.advance(2000);
  out.pointerIn = { table: table(), held: $("held").hidden ? null : $("held").textContent, count: $("count").textContent };
  tbody.dispatch("pointerleave");
  p.advance(0);
  out.pointerOut = { table: table(), held: $("held").hidden ? null : $("held").textContent };
  for (let n = 8; n <= 600; n += 1) p.sockets[0].server(alarm(n));
  p.advance(300);
  const oldest = tbody.lastChild;
  oldest.dispatch("focusin"); // keyboard focus on the oldest row (the 500th)
  for (let n = 601; n <= 610; n += 1) p.sockets[0].server(alarm(n));
  p.advance(1000);
  out.focusIn = { rows: table().length, top: table()[0], focusedStays: tbody.contains(oldest),
                  held: $("held").hidden ? null : $("held").textContent };
  oldest.dispatch("focusout", { relatedTarget: tbody.children[3] }); // Tab to another row: still in
  p.advance(300);
  out.focusMoved = { top: table()[0] };
  $("held").dispatch("click"); // "show"
  out.shown = { top: table()[0], rows: table().length, held: $("held").hidden ? null : $("held").textContent };
} else if (scenario === "gap") {
  submit({ token: "tok" });
  hello(p.sockets[0]);
  for (const n of [1, 2]) p.sockets[0].server(alarm(n));
  p.advance(300);
  $("disconnect").dispatch("click");
  submit();
  hello(p.sockets[1], { since: alarmId(2), oldest_id: alarmId(9), gap: true });
  p.sockets[1].server(alarm(10));
  p.advance(300);
  out.gap = { ...shows(), separator: $("alarms").children[1].textContent };
} else if (scenario === "target") {
  submit({ token: "tok" });
  hello(p.sockets[0]);
  p.sockets[0].server(alarm(1, "a"));
  p.advance(300);
  const reads = () => p.fetches.filter((url) => url.includes("/v1/targets/")).length;
  $("alarms").children[0].children[1].dispatch("click"); // a cell of the row
  await p.settle();
  const panel = () => $("details").textContent;
  out.first = { reads: reads(), panel: panel() };
  p.advance(2000);
  await p.settle();
  out.second = { reads: reads(), panel: panel() };
  p.advance(2000);
  await p.settle();
  out.third = { reads: reads() };
  dots()[0].dispatch("click"); // a dot opens it too
  await p.settle();
  out.dot = { reads: reads(), selected: $("alarms").children[0].classList.contains("selected") };
  $("disconnect").dispatch("click"); // read once more, saying so, then no request at all
  await p.settle();
  const afterDisconnect = reads();
  p.advance(6000);
  await p.settle();
  out.disconnected = { reads: reads() - afterDisconnect, panel: panel() };
  submit(); // Connect again: the reads resume with the feed
  await p.settle();
  p.advance(2000);
  await p.settle();
  out.reconnected = { reads: reads() - afterDisconnect, panel: panel() };
} else if (scenario === "title") {
  submit({ token: "tok" });
  hello(p.sockets[0]);
  p.sockets[0].server(alarm(1));
  const visible = p.doc.title;
  p.doc.hidden = true;
  for (const n of [2, 3, 4]) p.sockets[0].server(alarm(n));
  const hidden = p.doc.title;
  p.doc.hidden = false;
  p.doc.dispatch("visibilitychange");
  out.titles = [visible, hidden, p.doc.title];
  out.roles = { status: $("status").getAttribute("role"), live: $("status").getAttribute("aria-live"),
                service: $("service").getAttribute("role") };
  out.countLine = $("count").parentNode.textContent.replace(/\s+/g, " ").trim();
} else {
  throw new Error(`no scenario ${scenario}`);
}
process.stdout.write(JSON.stringify(out) + "\n");
process.exit(0); // the page's intervals (fake) hold nothing, but say so
