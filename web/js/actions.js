// Step 2 of the console: take a reference of the chosen sample, or reposition it to the
// chosen reference — one button, the API's own defaults (read from its OpenAPI schema,
// never copied here). Every engineering setting (method, strategy, gains, Δt, tolerances,
// iterations) is behind the Advanced disclosure, bounded as the API bounds it, and a value
// out of range is refused before a request in the form's own words.

import { post } from "./api.js";
import { confirmMove } from "./dialog.js";
import { field, fill, h } from "./dom.js";
import { bound, inFormWords, outOfRange } from "./fields.js";
import { allows, num } from "./format.js";
import { remedyBox } from "./remedy.js";
import { siteSelect } from "./sites.js";

const poseWords = (t, r, dt = 3, dr = 2) => `t = (${t.map((v) => num(v, dt)).join(", ")}) mm, ` +
  `θu = (${r.map((v) => num(v, dr)).join(", ")})°`;

// The reposition form: [name, caption, unit, input attributes, shown per API unit, digits];
// defaults and bounds come from the API. The translation tolerance is shown in µm, as every
// error on the page.
const REPOSITION_FIELDS = [
  ["lambda_t", "Translation gain λt", "1/s", { step: "any" }],
  ["lambda_r", "Rotation gain λr", "1/s", { step: "any" }],
  ["control_step_s", "Control step Δt", "s", { step: "any" }],
  ["tol_t_mm", "Translation tolerance", "µm", { step: "any" }, 1000, 1],
  ["tol_r_deg", "Rotation tolerance", "°", { step: "any" }, 1, 3],
  ["k_converged", "Iterations within tolerance", "", { step: "1" }],
  ["k_diverging", "Growing iterations to fail", "", { step: "1" }],
  ["max_iterations", "Most iterations", "", { step: "1" }],
];
/** The API's field names in the form's words (its errors name the fields so). */
export const REPOSITION_LABELS = {
  lambda_t: "λt", lambda_r: "λr", control_step_s: "Δt", tol_t_mm: "Translation tolerance",
  tol_r_deg: "Rotation tolerance", k_converged: "Iterations within tolerance",
  k_diverging: "Growing iterations to fail", max_iterations: "Most iterations",
  method: "Pose method", strategy: "Strategy", lambda_0: "λ0", lambda_inf: "λ∞", dt: "Δt",
};
const METHOD_WORDS = { "pca+icp": "PCA + ICP refinement", pca: "PCA (the paper's method)" };
const STRATEGY_WORDS = { fast: "Fast (coarse scans while far)",
  paper: "The paper's (a full scan every step)" };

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
    this.acquireButton = h("button", { type: "button", class: "acquire", onclick: () => this.acquire() },
      "Acquire reference");
    this.root = h("section", { class: "panel actions step step-2", dataset: { step: "2" } },
      h("h2", {}, h("span", { class: "step-no" }, "2"), "Take a reference or reposition"),
      this.context, this.repositionForm(), this.warning, this.message);
    parent.append(this.root);
    this.update();
  }

  repositionForm() {
    this.inputs = {};
    this.site = siteSelect(); // a marked site of the reference (sites.js), or none
    this.method = h("select", { name: "method", onchange: () => this.renderHints() });
    this.strategy = h("select", { name: "strategy", onchange: () => this.renderHints() });
    this.hints = {};
    this.scales = Object.fromEntries(REPOSITION_FIELDS.map(([name, , , , k]) => [name, k ?? 1]));
    this.units = Object.fromEntries(REPOSITION_FIELDS.map(([name, , unit, , , d]) =>
      [name, [unit, d ?? 3]]));
    this.captions = Object.fromEntries(REPOSITION_FIELDS.map(([name, caption]) => [name, caption]));
    const fields = REPOSITION_FIELDS.map(([name, caption, unit, attrs]) => {
      const input = h("input", { name, type: "number", ...attrs,
        oninput: (e) => {
          e.target.dataset.touched = "1";
          e.target.removeAttribute("aria-invalid");
          // A refusal of the form's values goes once they are changed: it is not about them now.
          if (this.message.querySelector(".form-refused")) fill(this.message);
        } });
      this.inputs[name] = input;
      // The note describes the field (aria-describedby), it is not part of its name.
      this.hints[name] = h("span", { class: "hint", id: `hint-${name}` });
      input.setAttribute("id", `field-${name}`);
      input.setAttribute("aria-describedby", `hint-${name}`);
      return h("div", { class: "field" },
        h("label", { class: "caption", for: `field-${name}` },
          unit ? `${caption} (${unit})` : caption), input, this.hints[name]);
    });
    this.repositionButton = h("button", { type: "submit", class: "primary reposition" }, "Reposition");
    // Why the button is off, in words beside it (a tooltip alone is missed).
    this.repositionWhy = h("span", { class: "muted small why-not", "aria-live": "polite" });
    this.advanced = h("details", { class: "advanced reposition-advanced" },
      h("summary", {}, "Advanced: pose method, strategy, gains, Δt, tolerances, iterations"),
      h("div", { class: "form-grid" }, field("Pose method", this.method),
        field("Strategy", this.strategy), field("Marked site", this.site.el), fields),
      h("p", { class: "muted small" }, "Filled in: the API's defaults, read from it. ",
        "Only what you change is sent; an empty field takes the default its note gives."));
    // novalidate: an out-of-range value is refused by this form, in its own words and
    // units, not by the browser's bubble.
    this.form = h("form", { class: "action reposition-form", novalidate: true,
      onsubmit: (e) => this.reposition(e) },
    h("div", { class: "row main-buttons" }, this.acquireButton, this.repositionButton),
    this.repositionWhy,
    h("p", { class: "muted small step-help" }, "A reference is a scan of the sample where it lies now, ",
      "kept as the pose to return to. Reposition moves the sample back to the chosen reference ",
      "with the product's defaults."),
    this.advanced);
    return this.form;
  }

  /** Fill the reposition form with the API's defaults and bounds (OpenAPI: RepositionRequest). */
  async loadDefaults() {
    try {
      const props = await this.app.repositionSchema();
      this.props = props;
      const options = (select, prop, words) => {
        const keep = select.dataset.touched ? select.value : null;
        fill(select, (prop?.enum ?? Object.keys(words)).map((v) =>
          h("option", { value: v }, words[v] ?? v)));
        select.value = keep ?? prop?.default ?? select.value;
        select.dataset.apiDefault = prop?.default ?? "";
        select.onchange = () => { select.dataset.touched = "1"; this.renderHints(); };
      };
      // The API's default strategy and method are the form's: read, never assumed.
      options(this.method, props.method, METHOD_WORDS);
      options(this.strategy, props.strategy, STRATEGY_WORDS);
      for (const [name, input] of Object.entries(this.inputs)) {
        bound(input, props[name], { scale: this.scales[name] });
        const d = props[name]?.default;
        if (input.dataset.touched) continue; // never overwrite what the user typed
        const none = d === null || d === undefined;
        input.value = none ? "" : String(d * this.scales[name]);
        input.dataset.apiDefault = input.value;
        input.placeholder = none ? "default" : "";
      }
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
    this.update();
  }

  setDevices(devices) {
    this.devices = devices;
    this.update();
  }

  update() {
    const busy = this.devices?.busy ?? null;
    const faulted = Boolean(this.devices?.hexapod.fault);
    const gate = (button, why) => {
      button.disabled = Boolean(why);
      button.title = why || "";
    };
    gate(this.acquireButton, needs(this.app, "operator") || (!this.sel.sample && "choose a sample")
      || (busy && `the rig is busy: ${busy}`));
    const whyNot = needs(this.app, "lims") ||
      (!this.defaultsLoaded && "reading the API's defaults") ||
      (!this.sel.reference && "choose a reference biopsy (step 1), or acquire one") ||
      (busy && `the rig is busy: ${busy}`)
      || (faulted && "the hexapod is faulted: clear the fault first");
    gate(this.repositionButton, whyNot);
    this.repositionWhy.textContent = whyNot ? ` Not now: ${whyNot}.` : "";
    // The one button to press next is the primary one: a reference first, then reposition.
    const refFirst = !this.sel.reference;
    this.acquireButton.classList.toggle("primary", refFirst);
    this.repositionButton.classList.toggle("primary", !refFirst);
  }

  async busyWith(button, text, work, retry = null, key = null) {
    const label = button.textContent;
    button.disabled = true;
    button.dataset.busy = "1";
    button.textContent = text;
    fill(this.message); // the last try's error goes with the new try
    if (key) this.app.dismiss(key);
    try {
      await work();
    } catch (exc) {
      fill(this.message, remedyBox(this.app, { text: exc.message, kind: exc.kind ?? "",
        retry, heading: "Failed" }));
    } finally {
      delete button.dataset.busy;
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
        this.app.toast(`Reference biopsy ${b.id} acquired: ${b.n_points} surface points.`, "ok",
          { key: "acquire" });
        this.showQuality(b);
        if (b.workspace_warning) {
          fill(this.warning, this.warning.firstChild, remedyBox(this.app, { text: b.workspace_warning,
            kind: "outside-workspace", heading: `Reference ${b.id} was taken near a limit` }));
          this.warning.lastChild.dataset.warning = "near-limit";
        }
        await this.onAcquired(b);
      } catch (exc) {
        throw wrapped(`Could not acquire a reference: ${exc.message}`, exc);
      }
    }, null, "acquire");
  }

  /** A reference the server found poor (few points, cut in fragments, less of the sample
   * than it showed before): its warning, and the offer to take it again. */
  showQuality(b) {
    const q = b.reference_quality ?? {}; // the reference check's (not the pose's figures)
    if (q.ok !== false && !q.warning) return;
    const facts = [Number.isFinite(q.surface_points) ? `${q.surface_points} surface points` : null,
      Number.isFinite(q.coverage_ratio) ? `${Math.round(100 * q.coverage_ratio)} % of what this ` +
        "sample showed before" : null,
      Number.isFinite(q.fragments) && q.fragments > 1 ? `in ${q.fragments} pieces` : null]
      .filter(Boolean).join(", ");
    fill(this.warning, h("div", { class: "remedy quality-warning", role: "alert",
      dataset: { warning: "quality" } },
    h("p", {}, h("strong", {}, `Reference ${b.id} may be poor: `), q.warning ?? "the scan found " +
      "less of the sample than expected", facts ? ` (${facts}).` : "."),
    h("p", {}, "Check that the sample lies in the field of view and is lit, then take it again; " +
      "a job to a poor reference may fail."),
    h("div", { class: "row" }, h("button", { type: "button", class: "primary retake",
      onclick: () => this.acquire() }, "Take it again"))));
  }

  async reposition(e) {
    e.preventDefault();
    // Refused here, in the form's words, before a request: what the API would refuse.
    const wrong = [];
    for (const [name, input] of Object.entries(this.inputs)) {
      const why = outOfRange(input, this.captions[name], this.units[name][0]);
      input.toggleAttribute("aria-invalid", Boolean(why));
      if (why) wrong.push(why);
    }
    if (wrong.length) {
      this.advanced.open = true;
      fill(this.message, h("div", { class: "remedy form-refused", role: "alert" },
        h("p", {}, h("strong", {}, "Not sent: "), `${wrong.join("; ")}.`)));
      return null;
    }
    const body = this.requestBody();
    const ref = this.sel.reference;
    const changed = Object.keys(body);
    const go = await confirmMove({
      title: `Reposition the sample to reference ${ref.id}?`,
      lines: ["The robot moves the sample step by step until it lies where the reference was " +
        "taken. The emergency stop (top right) halts it at any time."],
      pairs: [["For", this.context.textContent.replace(/^For /, "").replace(/\.$/, "")],
        // The one pose a person sees here, its frame named: the sample's PCA frame (the
        // simulator's placements are of the model's own frame, a fixed offset from it).
        ["Reference pose (estimate)", `${poseWords(ref.pose.slice(0, 3), ref.pose.slice(3))}, ` +
          "of the sample's PCA frame in the OCT frame"],
        ["Settings", changed.length ? `the API's defaults, but ${changed.map((n) =>
          `${REPOSITION_LABELS[n] ?? n} ${this.shown(n, body[n])}`).join(", ")}`
          : "the product's defaults"]],
      confirm: "Reposition",
    });
    if (!go) return null;
    return this.startJob(ref.id, body);
  }

  /** What the form sends: only what differs from the API's defaults (so an empty body is
   * the API's own default run, whatever the server makes it). */
  requestBody() {
    const body = {};
    if (this.site?.value() != null) body.site_id = this.site.value(); // a marked site chosen
    for (const select of [this.method, this.strategy]) {
      if (select.value && select.value !== select.dataset.apiDefault) body[select.name] = select.value;
    }
    for (const [name, input] of Object.entries(this.inputs)) {
      if (input.disabled || input.value === "" || input.value === input.dataset.apiDefault) continue;
      body[name] = Number(input.value) / this.scales[name];
    }
    return body;
  }

  shown(name, value) {
    if (typeof value !== "number") return String(value);
    const [unit] = this.units[name] ?? [""];
    return `${String(Number((value * (this.scales[name] ?? 1)).toPrecision(4)))}${unit ? ` ${unit}` : ""}`;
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
        throw wrapped(`Could not start the repositioning: ${inFormWords(exc.message, REPOSITION_LABELS)}`, exc);
      }
    }, null, "reposition");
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
