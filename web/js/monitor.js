// The monitoring page (any role, read-only): the rig's devices, its current job followed
// live, its recent jobs, and the 3D view; for people watching remotely.

import { get } from "./api.js";
import { DevicesPanel } from "./devices.js";
import { fill, h } from "./dom.js";
import { degrees, micrometres, stateWords, TERMINAL, when } from "./format.js";
import { JobView } from "./jobview.js";
import { namesOf } from "./names.js";
import { scenePanel } from "./scene.js";

const POLL_MS = 3000;

/** The job's patient and sample, filled in once read (cached per id); a viewer, who reads no
 * patient records, sees the reference biopsy it went back to. */
function nameCell(app, job) {
  const td = h("td", { class: "who-cell" }, "…");
  if (!app.allows("lims")) return fill(td, `reference ${job.biopsy_id}`);
  namesOf(job).then(({ patient, sample }) => fill(td, `${patient.external_id} · ${sample.label}`))
    .catch(() => fill(td, `reference ${job.biopsy_id}`));
  return td;
}

export function mountMonitor(container, app) {
  const left = h("div", { class: "col-left" });
  const right = h("div", { class: "col-main" });
  container.append(h("div", { class: "layout monitor" }, left, right));
  const devices = new DevicesPanel(left, app);
  const recentBody = h("tbody");
  const recent = h("section", { class: "panel recent" }, h("h2", {}, "Recent jobs"),
    h("table", { class: "jobs" }, h("thead", {}, h("tr", {},
      ["job", "patient · sample", "state", "iterations", "final |t| (µm)", "final |θu| (°)", "started", "by"].map((c) =>
        h("th", {}, c)))), recentBody));
  const current = h("div", { class: "job-slot" });
  const status = h("p", { class: "panel now", dataset: { live: "" } }, "Reading the rig's jobs…");
  right.append(status, current, recent);
  let view = null;
  let viewedId = null;
  let scene = null;
  const offDevices = app.onDevices((d) => {
    if (d && !scene) {
      scene = scenePanel(d.grid.fov_mm);
      right.insertBefore(scene, recent);
    }
  });

  /** Follow the running job, or show the latest one from its trace while the rig is idle. */
  function watch(job, live) {
    status.dataset.live = live ? "1" : "";
    status.textContent = live ? `The rig is repositioning now: job ${job.id}.`
      : `The rig is not repositioning now. The latest job, ${job.id}:`;
    if (job.id === viewedId) return;
    viewedId = job.id;
    view?.dispose();
    view = new JobView(current, { app, readOnly: true, advancedOpen: true });
    view.show(job);
  }

  async function poll() {
    try {
      const jobs = (await get("jobs?limit=15")).items;
      fill(recentBody, jobs.length ? jobs.map((j) => {
        const e = j.error;
        const norm = (a) => Math.hypot(...a);
        return h("tr", { dataset: { state: j.state } },
          h("td", {}, h("a", { href: `#/jobs/${j.id}` }, `#${j.id}`)),
          nameCell(app, j),
          h("td", {}, stateWords(j.state, j.reason)),
          h("td", {}, String(j.iteration)),
          h("td", {}, e ? micrometres(norm(e.slice(0, 3))).replace(" µm", "") : "–"),
          h("td", {}, e ? degrees(norm(e.slice(3))).replace("°", "") : "–"),
          h("td", {}, when(j.started_at)), h("td", {}, j.created_by));
      }) : h("tr", {}, h("td", { colspan: "8", class: "muted" }, "No job yet.")));
      const live = jobs.find((j) => !TERMINAL.has(j.state));
      if (live) watch(live, true);
      else if (jobs.length) watch(jobs[0], false);
      else status.textContent = "The rig has not repositioned a sample yet.";
    } catch (exc) {
      if (exc.name !== "AbortError") app.toast(`Monitoring: ${exc.message}`, "error");
    }
  }
  poll();
  const timer = setInterval(() => { if (!document.hidden) poll(); }, POLL_MS);

  return () => {
    clearInterval(timer);
    offDevices();
    view?.dispose();
    devices.dispose();
    container.replaceChildren();
  };
}
