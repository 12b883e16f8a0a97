// A small fake browser for the operator page's wiring (operator.js `wirePage`), for
// tests/api/operator_page.mjs: the page's own operator.html parsed into a tree of fake elements
// (ids, nesting and attributes as written), fake WebSockets driven by the test, fake timers on a
// fake clock, a fake fetch and sessionStorage. Only what the page uses is here; events bubble
// (but pointerenter / pointerleave, as in a browser).
import { readFileSync } from "node:fs";

const NO_BUBBLE = new Set(["pointerenter", "pointerleave"]);
const VOID = new Set(["meta", "input", "br", "img", "link"]);

class FakeText {
  constructor(data) {
    this.data = String(data);
    this.parentNode = null;
  }
  get textContent() { return this.data; }
}

class FakeElement {
  constructor(doc, tag) {
    Object.assign(this, { ownerDocument: doc, localName: tag.toLowerCase(), childNodes: [], parentNode: null });
    this.tagName = this.localName.toUpperCase();
    this.attrs = new Map();
    this.listeners = {};
    this.style = {};
    this.dataset = {};
    this.className = "";
    Object.assign(this, { value: "", title: "", tabIndex: -1, colSpan: 1 });
  }
  get hidden() { return this.attrs.has("hidden"); }
  set hidden(on) { if (on) this.attrs.set("hidden", ""); else this.attrs.delete("hidden"); }
  get disabled() { return this.attrs.has("disabled"); }
  set disabled(on) { if (on) this.attrs.set("disabled", ""); else this.attrs.delete("disabled"); }
  setAttribute(key, value) { this.attrs.set(key, String(value)); }
  getAttribute(key) { return this.attrs.has(key) ? this.attrs.get(key) : null; }
  hasAttribute(key) { return this.attrs.has(key); }
  removeAttribute(key) { this.attrs.delete(key); }
  get classList() {
    const names = () => new Set(this.className.split(/\s+/).filter(Boolean));
    const write = (set) => { this.className = [...set].join(" "); };
    return {
      contains: (name) => names().has(name),
      add: (name) => { const set = names(); set.add(name); write(set); },
      remove: (name) => { const set = names(); set.delete(name); write(set); },
      toggle: (name, force) => {
        const set = names();
        const on = force === undefined ? !set.has(name) : force;
        if (on) set.add(name); else set.delete(name);
        write(set);
        return on;
      },
    };
  }
  get children() { return this.childNodes.filter((n) => n instanceof FakeElement); }
  get firstChild() { return this.childNodes[0] ?? null; }
  get lastChild() { return this.childNodes.at(-1) ?? null; }
  get textContent() { return this.childNodes.map((n) => n.textContent).join(""); }
  set textContent(text) { this.replaceChildren(...(String(text) ? [new FakeText(text)] : [])); }
  detach(node) {
    if (node.parentNode) node.parentNode.childNodes.splice(node.parentNode.childNodes.indexOf(node), 1);
    node.parentNode = this;
    return node;
  }
  appendChild(node) { this.childNodes.push(this.detach(node)); return node; }
  append(...nodes) { for (const node of nodes) this.appendChild(node); }
  prepend(...nodes) { this.childNodes.unshift(...nodes.map((n) => this.detach(n))); }
  insertBefore(node, ref) {
    this.detach(node);
    const at = ref ? this.childNodes.indexOf(ref) : -1;
    this.childNodes.splice(at < 0 ? this.childNodes.length : at, 0, node);
    return node;
  }
  removeChild(node) {
    this.childNodes.splice(this.childNodes.indexOf(node), 1);
    node.parentNode = null;
    return node;
  }
  replaceChildren(...nodes) {
    for (const node of this.childNodes) node.parentNode = null;
    this.childNodes = [];
    this.append(...nodes);
    this.ownerDocument.replaced.set(this, (this.ownerDocument.replaced.get(this) ?? 0) + 1);
  }
  contains(node) {
    for (let n = node; n; n = n.parentNode) if (n === this) return true;
    return false;
  }
  closest(tag) {
    for (let n = this; n instanceof FakeElement; n = n.parentNode) if (n.localName === tag) return n;
    return null;
  }
  addEventListener(type, fn) { (this.listeners[type] ??= []).push(fn); }
  /** A browser's event on this element: { type, target, ...props }; returns the event. */
  dispatch(type, props = {}) {
    const event = { type, target: this, defaultPrevented: false, ...props };
    event.preventDefault = () => { event.defaultPrevented = true; };
    for (let n = this; n; n = NO_BUBBLE.has(type) ? null : n.parentNode) {
      for (const fn of n.listeners?.[type] ?? []) fn(event);
    }
    return event;
  }
}

/** operator.html as fake elements: { doc, body } (comments, the doctype, style text skipped). */
function parsePage(doc, html) {
  const body = new FakeElement(doc, "body");
  const stack = [body];
  const source = html.replace(/<!--[\s\S]*?-->/g, "").replace(/<!doctype[^>]*>/i, "")
    .replace(/<style>[\s\S]*?<\/style>/, "");
  const tags = /<(\/?)([a-zA-Z]+)([^>]*)>|([^<]+)/g;
  for (const [, close, name, rest, text] of source.matchAll(tags)) {
    const top = stack.at(-1);
    if (text !== undefined) {
      if (text.trim()) top.appendChild(new FakeText(text));
      continue;
    }
    if (close) {
      if (top.localName === name.toLowerCase() && stack.length > 1) stack.pop();
      continue;
    }
    const element = new FakeElement(doc, name);
    for (const [, key, , value] of rest.matchAll(/([\w-]+)(="([^"]*)")?/g)) element.setAttribute(key, value ?? "");
    if (element.getAttribute("id")) doc.ids.set(element.getAttribute("id"), element);
    top.appendChild(element);
    if (!VOID.has(element.localName)) stack.push(element);
  }
  return body;
}

/** Timers on a fake clock: `advance(ms)` runs what falls due, in order, new ones included. */
function fakeTimers() {
  const clock = { ms: 1_765_600_000_000 };
  let next = 1;
  const timers = new Map(); // id -> { at, fn, every }
  const add = (fn, ms, every) => { timers.set(next, { at: clock.ms + Math.max(0, ms), fn, every }); return next++; };
  const advance = (ms) => {
    const end = clock.ms + ms;
    for (;;) {
      const due = [...timers].filter(([, t]) => t.at <= end).sort((a, b) => a[1].at - b[1].at)[0];
      if (!due) break;
      const [id, timer] = due;
      clock.ms = Math.max(clock.ms, timer.at);
      if (timer.every) timer.at += timer.every; else timers.delete(id);
      timer.fn();
    }
    clock.ms = end;
  };
  return {
    clock, advance, pending: () => timers.size,
    setTimeout: (fn, ms = 0) => add(fn, ms, 0),
    clearTimeout: (id) => timers.delete(id),
    setInterval: (fn, ms) => add(fn, ms, ms),
    clearInterval: (id) => timers.delete(id),
  };
}

/**
 * The page, wired: { doc, win, $, sockets, fetches, advance, settle, clock }. `sockets` are the
 * fake WebSockets the page opened, each with url, protocols, closed (code), and server(frame) /
 * drop(code) to play the server's part. `fetches` the URLs the page fetched; `targets` (id -> view)
 * what GET /v1/targets answers.
 */
export async function openPage({ moduleUrl, htmlPath, targets = {} }) {
  const doc = { ids: new Map(), replaced: new Map(), listeners: {}, hidden: false };
  doc.getElementById = (id) => doc.ids.get(id) ?? null;
  doc.createElement = (tag) => new FakeElement(doc, tag);
  doc.createElementNS = (ns, tag) => new FakeElement(doc, tag);
  doc.createTextNode = (text) => new FakeText(text);
  doc.addEventListener = (type, fn) => { (doc.listeners[type] ??= []).push(fn); };
  doc.dispatch = (type) => { for (const fn of doc.listeners[type] ?? []) fn({ type }); };
  const html = readFileSync(htmlPath, "utf8");
  doc.body = parsePage(doc, html);
  doc.title = html.match(/<title>([^<]*)<\/title>/)[1];

  const timers = fakeTimers();
  const sockets = [];
  class FakeSocket {
    constructor(url, protocols) {
      Object.assign(this, { url, protocols: protocols ?? null, closed: null });
      sockets.push(this);
    }
    server(frame) { this.onmessage?.({ data: JSON.stringify(frame) }); }
    drop(code, reason = "") {
      if (this.closed !== null) return;
      this.closed = code;
      this.onclose?.({ code, reason });
    }
    close(code = 1000, reason = "") { this.drop(code, reason); }
  }
  const storage = new Map();
  const fetches = [];
  const win = {
    ...timers,
    location: { href: "http://hvwatch.test/operator" },
    WebSocket: FakeSocket,
    sessionStorage: {
      getItem: (key) => storage.get(key) ?? null,
      setItem: (key, value) => storage.set(key, String(value)),
      removeItem: (key) => storage.delete(key),
    },
    fetch: async (url) => {
      fetches.push(url);
      const path = new URL(url).pathname;
      const json = (status, body) => ({ ok: status === 200, status, statusText: "", json: async () => body });
      if (path === "/v1/status") {
        return json(200, { redis: true, workers_alive: 1, lag_s: 0.01, backlog: 0, shed_steps: 0, expired_steps: 0 });
      }
      const id = decodeURIComponent(path.replace("/v1/targets/", ""));
      return id in targets ? json(200, targets[id]) : json(404, { detail: `target '${id}' is not tracked` });
    },
  };
  const page = await import(moduleUrl);
  page.wirePage(doc, win, { now: () => timers.clock.ms });
  const settle = () => new Promise((resolve) => setImmediate(resolve)); // the page's awaits run
  return { page, doc, win, $: doc.getElementById, sockets, fetches, storage, settle, ...timers };
}
