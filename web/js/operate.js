// The console page, for a pathologist: the main flow in three steps side by side, in sight
// without scrolling on a laptop — (1) find or register the patient and sample and choose its
// reference, (2) take a reference or reposition to it, (3) the result in plain words with its
// rig time and the comparison — and below them the job's plots, the 3D view, the devices with
// the robot's jog, and the simulator.

import { get, post } from "./api.js";
import { ActionsPanel } from "./actions.js";
import { DevicesPanel } from "./devices.js";
import { fill, h } from "./dom.js";
import { sentence, TERMINAL } from "./format.js";
import { JobView } from "./jobview.js";
import { RecordsPanel } from "./records.js";
import { scenePanel, syncFollowupLegend } from "./scene.js";
import { SimulatorPanel } from "./sim.js";
import { StatusPanel } from "./status.js";

const NO_JOB = "No repositioning yet: choose a sample and its reference, then press Reposition.";

export function mountConsole(container, app) {
  const flow = h("div", { class: "flow" });
  const below = h("div", { class: "below" });
  const details = h("div", { class: "below-main" });
  const side = h("div", { class: "below-side" });
  container.append(flow, below);
  below.append(details, side);
  const jobSlot = h("div", { class: "job-slot" });
  details.append(jobSlot);

  const result = h("section", { class: "panel step step-3 result", dataset: { step: "3" } },
    h("h2", {}, h("span", { class: "step-no" }, "3"), "Result and comparison"));
  const status = new StatusPanel(result, app);
  status.idle(NO_JOB);
  status.onRemedy = () => jobView?.remedy.scrollIntoView({ block: "center", behavior: "smooth" });

  let jobView = null;
  const placeholder = h("section", { class: "panel job" }, h("h2", {}, "Repositioning"),
    h("p", { class: "muted" }, "The plots of a repositioning appear here once one runs."));
  const starting = h("section", { class: "panel job starting" }, h("h2", {}, "Repositioning"),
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
      status,
      onRetry: (biopsyId, body) => actions.startJob(biopsyId, body),
      onEnd: async (ended) => {
        app.refreshDevices();
        await records.reloadBiopsies();
        const back = ended.state === "converged" || ended.state === "settled";
        if (live && back && ended.followup_biopsy_id) {
          await showFollowup(ended.followup_biopsy_id);
        }
        if (live) {
          app.toast(`Repositioning ${ended.id}: ${ended.state}.`, back ? "ok" : "warn",
            { key: "job" });
        }
      },
    });
    jobView.show(job);
  }

  const records = new RecordsPanel(flow, app, {
    onSelect: (sel) => {
      actions.setSelection(sel);
      simulator.setReference(sel.reference);
    },
  });
  const actions = new ActionsPanel(flow, app, {
    onAcquired: (biopsy) => records.reloadBiopsies({ reference: biopsy.id }),
    onJobStarted: async (job) => {
      starting.remove();
      // What the server warns of at the start (a travel limit near): said now, in step 3.
      if (job.warnings?.length) {
        app.toast(`Repositioning ${job.id}: ${job.warnings.map(sentence).join(" ")}`, "warn", { key: "job" });
      } else app.dismiss("job");
      await showFollowup(null);
      showJob(job, { live: true });
    },
    // While the POST is on its way the last job's verdict is not the new job's: set aside.
    onJobStarting: (biopsyId) => {
      fill(starting.querySelector("p"), `Starting a repositioning to reference ${biopsyId}…`);
      status.starting(`Starting: the robot is about to move the sample to reference ${biopsyId}…`);
      if (jobView) jobView.root.hidden = true;
      placeholder.remove();
      jobSlot.append(starting);
    },
    onJobNotStarted: () => {
      starting.remove();
      if (jobView) {
        jobView.root.hidden = false;
        jobView.tell();
      } else {
        jobSlot.append(placeholder);
        status.idle(NO_JOB);
  status.onRemedy = () => jobView?.remedy.scrollIntoView({ block: "center", behavior: "smooth" });
      }
    },
  });
  flow.append(result);
  const devices = new DevicesPanel(side, app);
  const simulator = new SimulatorPanel(side, app);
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
      details.append(scene);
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
      app.toast(`Could not read the jobs: ${exc.message}`, "error", { key: "jobs" });
    }
    ready = true;
  })();

  return () => {
    offDevices();
    jobView?.dispose();
    devices.dispose();
    simulator.dispose();
    records.dispose();
    actions.dispose();
    container.replaceChildren();
  };
}
