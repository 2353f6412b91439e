// The console's entry: sign in (the login URL `octservo serve` prints, or a pasted token),
// the header, the always-visible emergency stop, the devices poll and the page routes:
//   #/              operate the rig (lims and up)     #/monitor        watch (any role)
//   #/jobs/ID       one servo job                     #/biopsies/ID    the biopsy viewer
//   #/calibration   the hand-eye calibration (admin)

import { ApiError, del, get, logIn, onUnauthorized, post } from "./api.js";
import { mountBanner } from "./banner.js";
import { mountBiopsy } from "./biopsy.js";
import { mountCalibration } from "./calibration.js";
import { fill, h } from "./dom.js";
import { allows } from "./format.js";
import { JobView } from "./jobview.js";
import { mountMonitor } from "./monitor.js";
import { mountConsole } from "./operate.js";
import { StatusPanel } from "./status.js";

const DEVICES_POLL_MS = 2500;
const TOAST_MS = 6000;
const MAX_TOASTS = 3; // the newest; the notification strip never grows past a few lines

const main = document.getElementById("main");
const header = document.getElementById("header");
const estop = document.getElementById("estop");
const toasts = document.getElementById("toasts");
const banner = document.getElementById("banner");
let bannerMounted = false;

const app = {
  session: null,
  devices: null,
  listeners: new Set(),
  allows(role) {
    return Boolean(this.session) && allows(this.session.role, role);
  },
  onDevices(fn) {
    this.listeners.add(fn);
    if (this.devices) fn(this.devices, null);
    return () => this.listeners.delete(fn);
  },
  async refreshDevices() {
    try {
      this.devices = await get("devices");
      this.listeners.forEach((fn) => fn(this.devices, null));
    } catch (exc) {
      this.listeners.forEach((fn) => fn(null, exc));
    }
  },
  /** The API's OpenAPI document (defaults, bounds, routes), read once. */
  openapi() {
    this.api ??= get("/openapi.json");
    this.api.catch(() => { this.api = null; });
    return this.api;
  },
  /** The properties of the API's RepositionRequest (defaults, bounds, descriptions). */
  async repositionSchema() {
    return (await this.openapi()).components.schemas.RepositionRequest.properties;
  },
  /**
   * A line in the top bar's notification strip (in the page's flow, over no data); a click
   * dismisses it. One line per `key` (what it is about: "hexapod-fault", "reposition"): a
   * new state of the same thing replaces the old line, never stacks beside it, and the same
   * words are never shown twice. A sticky one (a halt not confirmed) stays until dismissed.
   */
  toast(text, kind = "info", { sticky = false, key = null } = {}) {
    const k = key ?? text;
    for (const old of [...toasts.children]) {
      if (old.dataset.key === k || old.textContent === text) old.remove();
    }
    const el = h("div", { class: `toast ${kind}`, role: kind === "error" ? "alert" : "status",
      title: "click to dismiss", dataset: { key: k }, onclick: () => el.remove() }, text);
    toasts.append(el);
    while (toasts.childElementCount > MAX_TOASTS) toasts.firstElementChild.remove();
    if (!sticky) setTimeout(() => el.remove(), TOAST_MS);
  },
  /** Take down the line about `key` (a new try of the same action: its old error goes). */
  dismiss(key) {
    for (const old of [...toasts.children]) if (old.dataset.key === key) old.remove();
  },
};

let unmount = null;
let poll = null;

function mountJob(container, _app, { id }) {
  // The job's own page: its status in words on top, its detail (the Advanced part) open.
  const top = h("section", { class: "panel step result job-page-status" });
  container.append(top);
  const status = new StatusPanel(top, app);
  const view = new JobView(container, { app, status, advancedOpen: true, onRetry: async (biopsyId, body) => {
    try {
      const job = await post(`biopsies/${biopsyId}/reposition`, body);
      location.hash = `#/jobs/${job.id}`;
    } catch (exc) {
      app.toast(`Could not start the repositioning again: ${exc.message}`, "error");
    }
  } });
  get(`jobs/${id}`).then((job) => view.show(job)).catch((exc) => app.toast(exc.message, "error"));
  return () => view.dispose();
}

function route() {
  unmount?.();
  main.replaceChildren();
  main.scrollTop = 0; // main scrolls (under the fixed top bar): a new page starts at its top
  const hash = location.hash.replace(/^#/, "") || "/";
  let m;
  if ((m = hash.match(/^\/jobs\/(\d+)$/))) unmount = mountJob(main, app, { id: Number(m[1]) });
  else if ((m = hash.match(/^\/biopsies\/(\d+)$/))) unmount = mountBiopsy(main, app, { id: Number(m[1]) });
  else if (hash === "/calibration" && app.allows("admin")) unmount = mountCalibration(main, app);
  else if (hash === "/monitor" || !app.allows("lims")) unmount = mountMonitor(main, app);
  else unmount = mountConsole(main, app);
  document.querySelectorAll("nav a").forEach((a) => {
    a.setAttribute("aria-current", String(a.getAttribute("href") === `#${hash}`));
  });
}

function renderHeader() {
  const s = app.session;
  fill(header,
    h("div", { class: "brand" }, h("strong", {}, "octservo"),
      h("span", { class: "muted" }, " · OCT sample repositioning")),
    h("nav", {}, app.allows("lims") ? h("a", { href: "#/" }, "Console") : null,
      h("a", { href: "#/monitor" }, "Monitor"),
      app.allows("admin") ? h("a", { href: "#/calibration" }, "Calibration") : null,
      h("a", { href: "/docs" }, "API docs")),
    h("div", { class: "who" }, h("span", { class: "rig-kind", id: "rig-kind" }),
      h("span", {}, `${s.name} (${s.role})`),
      h("button", { class: "quiet", onclick: signOut }, "Sign out")));
}

function updateRigKind(d) {
  const el = document.getElementById("rig-kind");
  if (el && d) {
    const sim = d.scanner.simulated || d.hexapod.simulated;
    el.textContent = sim ? "SIMULATED devices" : "real devices";
    el.className = `rig-kind ${sim ? "sim" : "real"}`;
  }
}

function showLogin(reason) {
  unmount?.();
  unmount = null;
  clearInterval(poll);
  app.session = null;
  setEstop();
  fill(banner);
  banner.dataset.state = "clear";
  fill(header, h("div", { class: "brand" }, h("strong", {}, "octservo")));
  const token = h("input", { type: "password", name: "token", required: true, autocomplete: "off",
    "aria-label": "token", placeholder: "paste your token" });
  const error = h("p", { class: "error", role: "alert" }, reason ?? "");
  const form = h("form", { class: "panel login", onsubmit: async (e) => {
    e.preventDefault();
    error.textContent = "";
    try {
      await logIn(token.value.trim());
      await start();
    } catch (exc) {
      error.textContent = exc instanceof ApiError && exc.status === 401
        ? "This token is unknown or revoked; ask an admin for a new one." : exc.message;
    }
  } },
  h("h1", {}, "Sign in"),
  h("p", {}, "Open the login URL that ", h("code", {}, "octservo serve"), " printed, or paste a token ",
    "(an admin issues them: ", h("code", {}, "octservo token create --role operator"), ")."),
  h("label", { class: "field" }, h("span", { class: "caption" }, "Token"), token),
  h("button", { type: "submit", class: "primary" }, "Sign in"), error);
  fill(main, form);
  token.focus();
}

async function signOut() {
  try {
    await del("session");
  } finally {
    showLogin("Signed out.");
  }
}

function setEstop() {
  const ok = app.allows("operator");
  estop.disabled = !ok;
  estop.title = !app.session ? "sign in first" : ok ? "halts the robot now and ends any job"
    : "needs the operator role";
}

estop.addEventListener("click", async () => {
  try {
    const r = await post("robot/stop");
    app.toast(`Emergency stop: the robot is halted (its controller confirmed it)${r.stopped_job_id ? ` and job ${r.stopped_job_id} stopped` : ""}.` +
      " The hexapod stays faulted until an operator clears the fault (the banner at the top).", "warn",
    { key: "hexapod-fault" });
  } catch (exc) {
    // 503 halt-unconfirmed: the stop was sent (or could not be), but the controller did not
    // confirm that nothing moves. Never "halted": say so, and what to do, until dismissed.
    const unconfirmed = /halt-unconfirmed/.test(exc.problem?.type ?? "");
    app.toast(unconfirmed
      ? `THE HALT IS NOT CONFIRMED — press the controller's own stop button now. ${exc.message}`
      : `The emergency stop failed: ${exc.message} Press the controller's own stop button.`,
    "error", { sticky: true, key: "hexapod-fault" });
  }
  app.refreshDevices();
});

async function start() {
  app.session = await get("session");
  document.body.dataset.role = app.session.role;
  renderHeader();
  setEstop();
  if (!bannerMounted) {
    bannerMounted = true;
    app.onDevices(updateRigKind);
    mountBanner(banner, app);
  }
  await app.refreshDevices();
  clearInterval(poll);
  poll = setInterval(() => { if (!document.hidden) app.refreshDevices(); }, DEVICES_POLL_MS);
  route();
}

onUnauthorized(() => {
  if (app.session) showLogin("Your session has ended: sign in again.");
});
window.addEventListener("hashchange", () => { if (app.session) route(); });

(async () => {
  // A token in the address bar (the server's /?token=… normally takes it itself): take it,
  // then drop it from the address bar and the history.
  const params = new URLSearchParams(location.search);
  const token = params.get("token");
  if (token) {
    history.replaceState(null, "", location.pathname + location.hash);
    try {
      await logIn(token);
    } catch {
      // start() below shows the login
    }
  }
  try {
    await start();
  } catch (exc) {
    showLogin(exc instanceof ApiError && exc.status === 401 ? "" : exc.message);
  }
})();
