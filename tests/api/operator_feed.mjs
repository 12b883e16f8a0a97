// Drives the operator page's AlarmFeed (api/static/operator.js) against a live API, for
// tests/api/test_operator.py. Usage: node operator_feed.mjs MODULE_URL BASE TOKEN MODE WANT [SINCE]
//   MODE resume: after the 3rd alarm, drop the connection (code 4000) once; stop after WANT alarms.
//   MODE once:   stop at the first status that ends the feed (e.g. refused).
//   MODE since:  a feed started with since = SINCE (the page's Connect after a Disconnect); stop
//                after WANT alarms.
// Prints one JSON line per event: {"url", "protocols"} per connection, {"status": ..., ...} or
// {"alarm": id}, then {"done": [ids]}.
const [moduleUrl, base, token, mode, wantText, since = null] = process.argv.slice(2);
const { AlarmFeed } = await import(moduleUrl);
const want = Number(wantText || "0");
const ids = [];
let dropped = false;
const say = (obj) => process.stdout.write(JSON.stringify(obj) + "\n");
const finish = (code = 0) => { say({ done: ids }); feed.stop(); setTimeout(() => process.exit(code), 50); };
const feed = new AlarmFeed({
  base, token, since,
  makeSocket: (url, protocols) => { say({ url, protocols: protocols ?? null }); return new WebSocket(url, protocols); },
  onAlarm: (alarm) => {
    ids.push(alarm.id);
    say({ alarm: alarm.id });
    if (mode === "resume" && ids.length === 3 && !dropped) {
      dropped = true;
      feed.socket.close(4000, "test drops the connection");
    }
    if (want && ids.length >= want) finish();
  },
  onStatus: (status, info) => {
    say({ status, ...info });
    if (mode === "once" && (status === "refused" || status === "stopped")) finish();
  },
});
feed.start();
setTimeout(() => finish(3), 30000);
