// The console page: devices and records on the left; actions, the 3D view and the current
// (or latest) servo job with its live convergence plots on the right.

import { get, post } from "./api.js";
import { ActionsPanel } from "./actions.js";
import { DevicesPanel } from "./devices.js";
import { fill, h } from "./dom.js";
import { TERMINAL } from "./format.js";
import { JobView } from "./jobview.js";
import { RecordsPanel } from "./records.js";
import { scenePanel, syncFollowupLegend } from "./scene.js";

export function mountConsole(container, app) {
  const left = h("div", { class: "col-left" });
  const right = h("div", { class: "col-main" });
  const top = h("div", { class: "top-row" });
  const jobSlot = h("div", { class: "job-slot" });
  container.append(h("div", { class: "layout" }, left, right));
  right.append(top, jobSlot);

  const devices = new DevicesPanel(left, app);
  let jobView = null;
  const placeholder = h("section", { class: "panel job" }, h("h2", {}, "Servo job"),
    h("p", { class: "muted" }, "No repositioning yet. Acquire a reference, choose it under ",
      "Biopsies, put the sample back, then press Reposition."));

  const starting = h("section", { class: "panel job starting" }, h("h2", {}, "Servo job"),
    h("p", { class: "muted", role: "status" }, ""));

  async function showFollowup(biopsyId) {
    if (!app.allows("lims")) return;
    try {
      await post("scene/followup", { biopsy_id: biopsyId });
      await syncFollowupLegend(scene);
    } catch {
      // the 3D view may be off (503): the plots and tables still tell the story
    }
  }

  function showJob(job, { live }) {
    jobView?.dispose();
    placeholder.remove();
    jobView = new JobView(jobSlot, {
      app,
      onRetry: (biopsyId, body) => actions.startJob(biopsyId, body),
      onEnd: async (ended) => {
        app.refreshDevices();
        await records.reloadBiopsies();
        const back = ended.state === "converged" || ended.state === "settled";
        if (live && back && ended.followup_biopsy_id) {
          await showFollowup(ended.followup_biopsy_id);
        }
        if (live) app.toast(`Job ${ended.id}: ${ended.state}.`, back ? "ok" : "warn");
      },
    });
    jobView.show(job);
  }

  const records = new RecordsPanel(left, app, {
    onSelect: (sel) => actions.setSelection(sel),
  });
  const actions = new ActionsPanel(top, app, {
    onAcquired: (biopsy) => records.reloadBiopsies({ reference: biopsy.id }),
    onJobStarted: async (job) => {
      starting.remove();
      await showFollowup(null);
      showJob(job, { live: true });
    },
    // While the POST is on its way the last job's verdict is not the new job's: set aside.
    onJobStarting: (biopsyId) => {
      fill(starting.querySelector("p"), `Starting a repositioning to reference ${biopsyId}…`);
      if (jobView) jobView.root.hidden = true;
      placeholder.remove();
      jobSlot.append(starting);
    },
    onJobNotStarted: () => {
      starting.remove();
      if (jobView) jobView.root.hidden = false;
      else jobSlot.append(placeholder);
    },
  });
  let scene = null;
  let looking = false;
  let ready = false; // the latest job is shown (or there is none)
  /** A job someone else started (the LIMS, another console): follow it here too. */
  async function followRunning() {
    if (looking || (jobView && !TERMINAL.has(jobView.job?.state))) return;
    looking = true;
    try {
      const running = (await get("jobs?state=running&limit=1")).items[0];
      if (running && running.id !== jobView?.job?.id) showJob(running, { live: true });
    } catch {
      // the next devices poll tries again
    } finally {
      looking = false;
    }
  }
  const offDevices = app.onDevices((d) => {
    if (!d) return;
    actions.setDevices(d);
    if (d.busy && ready) followRunning();
    if (!scene) {
      scene = scenePanel(d.grid.fov_mm);
      top.append(scene);
    }
  });

  (async () => {
    jobSlot.append(placeholder);
    await Promise.all([records.load(), actions.loadDefaults()]);
    try {
      const running = (await get("jobs?state=running&limit=1")).items[0];
      const latest = running ?? (await get("jobs?limit=1")).items[0];
      if (latest && !jobView) showJob(latest, { live: Boolean(running) });
    } catch (exc) {
      app.toast(`Could not read the jobs: ${exc.message}`, "error");
    }
    ready = true;
  })();

  return () => {
    offDevices();
    jobView?.dispose();
    devices.dispose();
    records.dispose();
    actions.dispose();
    container.replaceChildren();
  };
}
