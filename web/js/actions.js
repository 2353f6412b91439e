// Actions on the rig: acquire a reference biopsy, (simulator) put the sample back at a
// random or given pose, reposition to the chosen reference with gains and tolerances (the
// API's own defaults, read from its OpenAPI schema, filled in).

import { post } from "./api.js";
import { confirmMove } from "./dialog.js";
import { field, fill, h } from "./dom.js";
import { allows, num } from "./format.js";
import { remedyBox } from "./remedy.js";
import { siteSelect } from "./sites.js";

const POSE_CAPTIONS = ["t x (mm)", "t y (mm)", "t z (mm)", "θu x (°)", "θu y (°)", "θu z (°)"];
const poseWords = (t, r, dt = 3, dr = 2) => `t = (${t.map((v) => num(v, dt)).join(", ")}) mm, ` +
  `θu = (${r.map((v) => num(v, dr)).join(", ")})°`;

// The reposition form: [name, caption, unit, input attributes, shown per API unit, digits];
// defaults come from the API. The translation tolerance is shown in µm, as every error on
// the page.
const REPOSITION_FIELDS = [
  ["lambda_t", "Translation gain λt", "1/s", { step: "any", min: "0.001", max: "100" }],
  ["lambda_r", "Rotation gain λr", "1/s", { step: "any", min: "0.001", max: "100" }],
  ["control_step_s", "Control step Δt", "s", { step: "any", min: "0.001" }],
  ["tol_t_mm", "Translation tolerance", "µm", { step: "any", min: "0.2", max: "10000" }, 1000, 1],
  ["tol_r_deg", "Rotation tolerance", "°", { step: "any", min: "0.0001", max: "45" }, 1, 3],
  ["k_converged", "Iterations within tolerance", "", { step: "1", min: "1", max: "100" }],
  ["k_diverging", "Growing iterations to fail", "", { step: "1", min: "1", max: "100" }],
  ["max_iterations", "Most iterations", "", { step: "1", min: "1", max: "1000" }],
];

// Fields that only the paper's strategy reads (its verdict on k iterations, its divergence).
const PAPER_ONLY = new Set(["k_converged", "k_diverging"]);

function needs(app, role) {
  return allows(app.session.role, role) ? "" : `needs the ${role} role`;
}

export class ActionsPanel {
  constructor(parent, app, { onJobStarted, onAcquired, onJobStarting = () => {}, onJobNotStarted = () => {} }) {
    this.app = app;
    this.onJobStarted = onJobStarted;
    this.onJobStarting = onJobStarting; // the previous job's verdict off the screen meanwhile
    this.onJobNotStarted = onJobNotStarted;
    this.onAcquired = onAcquired;
    this.sel = {};
    this.devices = null;
    this.context = h("p", { class: "context" }, "Choose a sample.");
    this.message = h("div", { class: "action-message" });
    this.warning = h("div", { class: "action-warning" });
    this.acquireButton = h("button", { class: "primary", onclick: () => this.acquire() },
      "Acquire reference");
    this.root = h("section", { class: "panel actions" }, h("h2", {}, "Actions"), this.context,
      h("div", { class: "action" }, h("h3", {}, "Reference biopsy"),
        h("p", { class: "muted" }, "A C-scan of the sample where it lies now, kept as the pose to return to."),
        this.acquireButton, this.warning),
      this.placementForm(), this.repositionForm(), this.message);
    parent.append(this.root);
    this.update();
  }

  placementForm() {
    this.mode = h("select", { name: "mode", onchange: () => this.update() },
      h("option", { value: "random" }, "at a random pose"),
      h("option", { value: "given" }, "at a given pose"));
    this.seed = h("input", { name: "seed", type: "number", min: "0", step: "1",
      placeholder: "any" });
    this.poseInputs = ["tx", "ty", "tz", "rx", "ry", "rz"].map((n) => h("input", {
      name: n, type: "number", step: "any", oninput: (e) => { e.target.dataset.touched = "1"; } }));
    // Six labelled fields on two rows of three (t then θu): they never wrap one by one.
    this.given = h("div", { class: "pose-inputs" },
      this.poseInputs.map((input, i) => field(POSE_CAPTIONS[i], input)));
    this.seedField = field("Seed", this.seed, "a number repeats a pose");
    this.placeButton = h("button", { type: "submit" }, "Put the sample back");
    this.placement = h("form", { class: "action", onsubmit: (e) => this.place(e) },
      h("h3", {}, "Simulator: put the sample back"),
      h("p", { class: "muted" }, "As a person would after taking the sample away: the true ",
        "placement of its frame in the OCT frame, which only the simulator knows (the controller ",
        "sees its own estimate)."),
      h("div", { class: "row" }, field("Where", this.mode), this.seedField), this.given,
      this.placeButton);
    return this.placement;
  }

  repositionForm() {
    this.inputs = {};
    this.site = siteSelect(); // a marked site of the reference (sites.js), or none
    this.method = h("select", { name: "method", onchange: () => this.renderHints() },
      h("option", { value: "pca+icp" }, "PCA + ICP refinement"),
      h("option", { value: "pca" }, "PCA (the paper's method)"));
    // The console asks for the fast strategy (issue 11): coarse scans while far, dead-beat
    // steps, the verdict from full scans; the paper's stays one choice away.
    this.strategy = h("select", { name: "strategy", onchange: () => this.renderHints() },
      h("option", { value: "fast" }, "Fast: coarse scans while far, verdict on full scans"),
      h("option", { value: "paper" }, "The paper's: its gains, a full scan every step"));
    this.hints = {};
    this.scales = Object.fromEntries(REPOSITION_FIELDS.map(([name, , , , k]) => [name, k ?? 1]));
    this.units = Object.fromEntries(REPOSITION_FIELDS.map(([name, , unit, , , d]) =>
      [name, [unit, d ?? 3]]));
    const fields = REPOSITION_FIELDS.map(([name, caption, unit, attrs]) => {
      const input = h("input", { name, type: "number", ...attrs,
        oninput: (e) => { e.target.dataset.touched = "1"; } });
      this.inputs[name] = input;
      // The note describes the field (aria-describedby), it is not part of its name.
      this.hints[name] = h("span", { class: "hint", id: `hint-${name}` });
      input.setAttribute("id", `field-${name}`);
      input.setAttribute("aria-describedby", `hint-${name}`);
      return h("div", { class: "field" },
        h("label", { class: "caption", for: `field-${name}` },
          unit ? `${caption} (${unit})` : caption), input, this.hints[name]);
    });
    this.repositionButton = h("button", { type: "submit", class: "primary" }, "Reposition");
    // Why the button is off, in words beside it (a tooltip alone is missed).
    this.repositionWhy = h("span", { class: "muted small why-not", "aria-live": "polite" });
    return h("form", { class: "action", onsubmit: (e) => this.reposition(e) },
      h("h3", {}, "Reposition to the reference"),
      h("div", { class: "form-grid" }, field("Pose method", this.method),
        field("Strategy", this.strategy), field("Marked site", this.site.el), fields),
      h("p", { class: "muted small" }, "Filled in: the API's defaults (the paper's gains). ",
        "An empty field takes the default its note gives."), this.repositionButton,
      this.repositionWhy);
  }

  /** Fill the reposition form with the API's defaults (OpenAPI: RepositionRequest). */
  async loadDefaults() {
    try {
      const props = await this.app.repositionSchema();
      this.props = props;
      for (const [name, input] of Object.entries(this.inputs)) {
        const d = props[name]?.default;
        if (input.dataset.touched) continue; // never overwrite what the user typed
        const none = d === null || d === undefined;
        input.value = none ? "" : String(d * this.scales[name]);
        input.placeholder = none ? "default" : "";
      }
      if (props.method?.default) this.method.value = props.method.default;
      this.renderHints();
      this.defaultsLoaded = true;
      this.root.dataset.ready = "1";
      this.update();
    } catch (exc) {
      this.message.textContent = `Could not read the API's defaults: ${exc.message}`;
    }
  }

  /**
   * The note under each field without a fixed default: the default that applies to the
   * chosen strategy and method (the API's x-default-by-strategy), in the field's unit; else
   * the API's description of how it is derived.
   */
  renderHints() {
    const props = this.props;
    if (!props) return;
    const strategy = this.strategy.value;
    const method = this.method.value;
    for (const [name, hint] of Object.entries(this.hints)) {
      const p = props[name] ?? {};
      // The fast strategy judges its verdict and divergence itself: these two do nothing there.
      const paperOnly = PAPER_ONLY.has(name);
      this.inputs[name].disabled = paperOnly && strategy !== "paper";
      if (paperOnly && strategy !== "paper") {
        fill(hint, "the paper's strategy only: the fast one judges on its own scans");
        continue;
      }
      if (p.default !== null && p.default !== undefined) {
        fill(hint);
        continue;
      }
      const d = p["x-default-by-strategy"]?.[strategy]?.[method];
      if (Number.isFinite(d)) {
        const [unit, digits] = this.units[name];
        const value = `${num(d * this.scales[name], digits)}${unit === "°" ? "" : " "}${unit}`;
        fill(hint, `empty: ${value}, the default with the ` +
          `${strategy === "paper" ? "paper's" : strategy} strategy and ${method}`);
        hint.dataset.default = String(d * this.scales[name]);
      } else {
        fill(hint, p.description ?? "");
        delete hint.dataset.default;
      }
    }
  }

  setSelection(sel) {
    this.sel = sel;
    this.site?.load(sel.reference);
    const parts = [];
    if (sel.patient) parts.push(`patient ${sel.patient.external_id}`);
    if (sel.sample) parts.push(`sample “${sel.sample.label}”`);
    if (sel.reference) parts.push(`reference biopsy ${sel.reference.id}`);
    fill(this.context, parts.length ? `For ${parts.join(" › ")}.` : "Choose a sample.");
    if (sel.reference) { // a given pose starts near the reference: a small offset from it
      this.poseInputs.forEach((input, i) => {
        if (!input.dataset.touched) input.value = num(sel.reference.pose[i] + (i < 3 ? 0.3 : 2), 3);
      });
    }
    this.update();
  }

  setDevices(devices) {
    const first = !this.devices;
    this.devices = devices;
    if (first && !this.sel.reference) { // a given pose starts in the middle of the view
      const [fx, fy, fz] = devices.grid.fov_mm;
      this.poseInputs.forEach((input, i) => {
        if (!input.dataset.touched) input.value = num([fx / 2, fy / 2, fz / 3, 0, 0, 0][i], 3);
      });
    }
    this.update();
  }

  update() {
    const busy = this.devices?.busy ?? null;
    const sim = this.devices ? this.devices.scanner.simulated : true;
    const faulted = Boolean(this.devices?.hexapod.fault);
    const gate = (button, why) => {
      button.disabled = Boolean(why);
      button.title = why || "";
    };
    gate(this.acquireButton, needs(this.app, "operator") || (!this.sel.sample && "choose a sample")
      || (busy && `the rig is busy: ${busy}`));
    gate(this.placeButton, needs(this.app, "operator") || (busy && `the rig is busy: ${busy}`));
    const whyNot = needs(this.app, "lims") ||
      (!this.defaultsLoaded && "reading the API's defaults") ||
      (!this.sel.reference && "choose a reference biopsy (Patients, samples, biopsies)") ||
      (busy && `the rig is busy: ${busy}`)
      || (faulted && "the hexapod is faulted: clear the fault first");
    gate(this.repositionButton, whyNot);
    this.repositionWhy.textContent = whyNot ? ` Not now: ${whyNot}.` : "";
    this.placement.hidden = !sim;
    this.given.hidden = this.mode.value !== "given";
    this.seedField.hidden = this.mode.value !== "random";
  }

  async busyWith(button, text, work, retry = null) {
    const label = button.textContent;
    button.disabled = true;
    button.textContent = text;
    fill(this.message);
    try {
      await work();
    } catch (exc) {
      fill(this.message, remedyBox(this.app, { text: exc.message, kind: exc.kind ?? "",
        retry, heading: "Failed" }));
    } finally {
      button.textContent = label;
      this.app.refreshDevices();
      this.update();
    }
  }

  acquire() {
    fill(this.warning);
    return this.busyWith(this.acquireButton, "Acquiring…", async () => {
      try {
        const b = await post(`samples/${this.sel.sample.id}/biopsies`);
        this.app.toast(`Reference biopsy ${b.id} acquired: ${b.n_points} surface points.`, "ok");
        if (b.workspace_warning) {
          this.app.toast(`Reference ${b.id}: taken near a travel limit (see Actions).`, "warn");
          fill(this.warning, remedyBox(this.app, { text: b.workspace_warning,
            kind: "outside-workspace", heading: `Reference ${b.id} was taken near a limit` }));
          this.warning.firstChild.dataset.warning = "near-limit";
        }
        await this.onAcquired(b);
      } catch (exc) {
        throw wrapped(`Could not acquire a reference: ${exc.message}`, exc);
      }
    });
  }

  async place(e) {
    e.preventDefault();
    const random = this.mode.value === "random";
    const body = random
      ? { random: true, ...(this.seed.value !== "" ? { seed: Number(this.seed.value) } : {}) }
      : { translation_mm: this.poseInputs.slice(0, 3).map((i) => Number(i.value)),
        rotation_deg: this.poseInputs.slice(3).map((i) => Number(i.value)) };
    const go = await confirmMove({
      title: "Put the sample back?",
      lines: ["The simulator takes the sample off the mount and puts it back, as a person would: " +
        "the sample moves (the robot does not)."],
      pairs: [["True placement", random ? "a random pose" + (body.seed !== undefined ? ` (seed ${body.seed})` : "")
        : poseWords(body.translation_mm, body.rotation_deg)]],
      confirm: "Put the sample back",
    });
    if (!go) return null;
    return this.busyWith(this.placeButton, "Placing…", async () => {
      try {
        const p = await post("sim/placement", body);
        this.app.toast(`Sample put back. True placement (simulator only): ` +
          `${poseWords(p.translation_mm, p.rotation_deg)}.`, "ok");
      } catch (exc) {
        throw wrapped(`Could not put the sample back: ${exc.message}`, exc);
      }
    });
  }

  async reposition(e) {
    e.preventDefault();
    const body = { method: this.method.value, strategy: this.strategy.value };
    if (this.site.value() !== null) body.site_id = this.site.value();
    for (const [name, input] of Object.entries(this.inputs)) {
      if (input.value !== "") body[name] = Number(input.value) / this.scales[name];
    }
    const ref = this.sel.reference;
    const go = await confirmMove({
      title: `Reposition the sample to reference ${ref.id}?`,
      lines: ["The robot moves the sample step by step until it lies where the reference was " +
        "taken. The emergency stop (top right) halts it at any time."],
      pairs: [["Reference pose (estimate)", poseWords(ref.pose.slice(0, 3), ref.pose.slice(3))],
        ["Method", this.method.selectedOptions[0]?.textContent ?? body.method],
        ["Strategy", this.strategy.selectedOptions[0]?.textContent ?? body.strategy]],
      confirm: "Reposition",
    });
    if (!go) return null;
    return this.startJob(ref.id, body);
  }

  /** Start a repositioning (the form's, or a failed job's again). */
  startJob(biopsyId, body) {
    return this.busyWith(this.repositionButton, "Starting…", async () => {
      this.onJobStarting(biopsyId);
      try {
        const job = await post(`biopsies/${biopsyId}/reposition`, body);
        this.onJobStarted(job);
      } catch (exc) {
        this.onJobNotStarted();
        throw wrapped(`Could not start the repositioning: ${exc.message}`, exc);
      }
    });
  }

  dispose() {
    this.root.remove();
  }
}

/** An Error with the API's problem kind kept (the remedy is matched on it). */
function wrapped(text, exc) {
  const err = new Error(text);
  err.kind = exc?.problem?.type ?? "";
  return err;
}
