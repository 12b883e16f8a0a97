// Runs the operator page's map and target-view helpers (api/static/operator.js) for
// tests/api/test_operator.py. Usage: node operator_view.mjs MODULE_URL REQUEST_JSON
//   {"layout": [alarms, width, height, pad, keep]} -> mapLayout's points (x, y, target_id),
//                                            metresPerPx and view (pad and keep optional)
//   {"scale": [metresPerPx, maxPx]}          -> scaleBar
//   {"rows": view}                           -> targetRows of a GET /v1/targets/{id} body
//   {"target": [base, token, targetId]}      -> fetchTarget against a live API, with targetRows
//   {"status": [base, token]}                -> fetchStatus against a live API, with serviceLine
//   {"line": [status, since]}                -> serviceLine of a GET /v1/status body (since optional)
//   {"down": answer}                         -> serviceDownLine of a failed fetchStatus answer
//   {"stopWhileWaiting": true}               -> the statuses of an AlarmFeed stopped while it waits
//                                            to reconnect (its socket closed with 1006)
// Prints one JSON line.
const [moduleUrl, requestText] = process.argv.slice(2);
const page = await import(moduleUrl);
const request = JSON.parse(requestText);
let out;
if (request.layout) {
  const { points, metresPerPx, view } = page.mapLayout(...request.layout);
  out = { metresPerPx, view, points: points.map((p) => ({ x: p.x, y: p.y, target_id: p.alarm.target_id })) };
} else if (request.scale) {
  out = page.scaleBar(...request.scale);
} else if (request.rows) {
  out = page.targetRows(request.rows);
} else if (request.target) {
  const answer = await page.fetchTarget(...request.target);
  out = answer.ok ? { ...answer, rows: page.targetRows(answer.view) } : answer;
  out.url = page.targetUrl(request.target[0], request.target[2]);
} else if (request.status) {
  const answer = await page.fetchStatus(...request.status);
  out = answer.ok ? { ...answer, line: page.serviceLine(answer.status) } : answer;
} else if (request.line) {
  out = page.serviceLine(...request.line);
} else if (request.down) {
  out = page.serviceDownLine(request.down);
} else if (request.stopWhileWaiting) {
  const statuses = [];
  const feed = new page.AlarmFeed({
    base: "http://127.0.0.1:1/operator", token: "t", onAlarm: () => {},
    onStatus: (state) => statuses.push(state),
    makeSocket: () => { const socket = {}; setTimeout(() => socket.onclose({ code: 1006, reason: "" }), 0); return socket; },
  });
  feed.start();
  await new Promise((resolve) => setTimeout(resolve, 20));
  feed.stop();
  out = { statuses, stopped: feed.stopped };
}
process.stdout.write(JSON.stringify(out) + "\n");
