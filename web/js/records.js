// Patients → samples → biopsies: find or register a patient and a sample, choose the
// reference biopsy to reposition to. Each biopsy shows its surface seen from above (a
// thumbnail), when and by whom it was acquired, its one point count, how much room the robot
// had at it, and a button that moves the robot back to its axes. Nothing is chosen for the
// user: what they chose last in this tab comes back after a reload, nothing else.

import { get, patch, post } from "./api.js";
import { field, fill, h } from "./dom.js";
import { allows, num, qualityWords, when } from "./format.js";
import { goToBiopsy, moveBlocked } from "./robot.js";

const REMEMBER = "octservo.selection";

function remembered() {
  try {
    return JSON.parse(sessionStorage.getItem(REMEMBER) ?? "{}") ?? {};
  } catch {
    return {};
  }
}

/** The axes near their limit at a biopsy's robot_q, against the rig's limits now. */
function nearLimits(b, workspace) {
  return (workspace ?? []).map((a, i) => {
    const q = b.robot_q?.[i];
    const room = Math.min(q - a.min, a.max - q);
    return { axis: a.axis, unit: a.unit === "mm" ? "mm" : "°", room, near: room < 0.1 * (a.max - a.min) };
  }).filter((a) => Number.isFinite(a.room) && a.near);
}

export class RecordsPanel {
  /** onSelect({patient, sample, reference, biopsies}) after every change of selection. */
  constructor(parent, app, { onSelect }) {
    this.app = app;
    this.onSelect = onSelect;
    this.patients = [];
    this.samples = [];
    this.biopsies = [];
    this.sel = { patient: null, sample: null, reference: null };
    this.search = h("input", { type: "search", name: "patient_search", placeholder: "type to filter",
      autocomplete: "off", oninput: () => this.renderPatients() });
    this.patientList = h("ul", { class: "choices", "aria-label": "patients" });
    this.sampleList = h("ul", { class: "choices", "aria-label": "samples" });
    this.biopsyList = h("ul", { class: "biopsies", "aria-label": "biopsies" });
    this.message = h("p", { class: "error", role: "alert" });
    this.sampleHead = h("h3", {}, "Samples");
    this.biopsyHead = h("h3", {}, "Biopsies");
    const lims = allows(app.session.role, "lims");
    this.patientInput = h("input", { name: "external_id", required: true, maxlength: 128,
      placeholder: "e.g. PAT-0001", autocomplete: "off" });
    this.labelInput = h("input", { name: "label", required: true, maxlength: 200,
      placeholder: "e.g. left wing" });
    this.kindInput = h("input", { name: "kind", required: true, maxlength: 100,
      placeholder: "e.g. insect, skin" });
    this.sampleForm = h("form", { class: "inline", onsubmit: (e) => this.createSample(e) },
      field("Sample label", this.labelInput), field("Tissue type", this.kindInput),
      h("button", { type: "submit", disabled: !lims }, "Register the sample"));
    // The chosen sample's notes: free text kept with it (PATCH /samples/{id}), lims and up.
    this.notesInput = h("textarea", { name: "notes", rows: 3, maxlength: 2000, disabled: !lims,
      placeholder: "Notes on this sample: what it is, how it was prepared, what to look at" });
    this.notesSaved = h("span", { class: "muted small", role: "status" });
    this.notesBox = h("form", { class: "notes", hidden: true,
      onsubmit: (e) => this.saveNotes(e) },
      field("Sample notes", this.notesInput),
      h("button", { type: "submit", disabled: !lims }, "Save the notes"), this.notesSaved);
    this.root = h("section", { class: "panel records step step-1", dataset: { step: "1" } },
      h("h2", {}, h("span", { class: "step-no" }, "1"), "Patients, samples, biopsies"),
      h("h3", {}, "Patients"), field("Find a patient (LIMS id)", this.search), this.patientList,
      h("form", { class: "inline", onsubmit: (e) => this.createPatient(e) },
        field("LIMS patient id", this.patientInput),
        h("button", { type: "submit", disabled: !lims }, "Register the patient")),
      this.sampleHead, this.sampleList, this.sampleForm,
      this.notesBox, this.biopsyHead, this.biopsyList, this.message);
    parent.append(this.root);
    this.offDevices = app.onDevices((d) => { if (d) this.devicesChanged(d); });
  }

  remember() {
    sessionStorage.setItem(REMEMBER, JSON.stringify({ patient: this.sel.patient?.id,
      sample: this.sel.sample?.id, reference: this.sel.reference?.id }));
  }

  devicesChanged(d) {
    const blocked = moveBlocked(this.app, d);
    if (blocked === this.blocked && this.workspace) return;
    this.blocked = blocked;
    this.workspace = d.robot?.workspace ?? [];
    if (this.biopsies.length) this.renderBiopsies();
  }

  async load() {
    try {
      // Newest first, as the API lists them; the user's own last pick in this tab comes back.
      const listed = (await get("patients?limit=1000")).items;
      // A patient registered while the list was on its way stays: the list may predate it.
      const ids = new Set(listed.map((p) => p.id));
      this.patients = [...listed, ...this.patients.filter((p) => !ids.has(p.id))]
        .sort((a, b) => b.id - a.id);
      this.renderPatients();
      if (this.sel.patient) return; // the user chose while the list loaded: their choice stands
      const mine = remembered();
      const keep = this.patients.find((p) => p.id === mine.patient);
      if (keep) await this.selectPatient(keep, { sample: mine.sample, reference: mine.reference });
      else this.changed();
    } catch (exc) {
      this.message.textContent = exc.message;
    }
  }

  renderPatients() {
    const q = this.search.value.trim().toLowerCase();
    const shown = this.patients.filter((p) => !q || p.external_id.toLowerCase().includes(q));
    fill(this.patientList, shown.length ? shown.slice(0, 60).map((p) =>
      h("li", {}, h("button", { type: "button", class: "choice",
        "aria-pressed": String(p.id === this.sel.patient?.id),
        onclick: () => this.selectPatient(p) },
        h("span", { class: "choice-id" }, p.external_id),
        h("span", { class: "choice-meta" }, `registered ${when(p.created_at)}`))))
      : h("li", { class: "muted" }, this.patients.length ? `No patient id contains “${q}”.`
        : "No patient registered yet."),
    shown.length > 60 ? h("li", { class: "muted" }, `… and ${shown.length - 60} more: type more of the id.`) : null);
  }

  async selectPatient(patient, { sample = null, reference = null } = {}) {
    this.sel = { patient, sample: null, reference: null };
    this.renderPatients();
    this.sampleHead.textContent = `Samples of ${patient.external_id}`;
    let samples;
    try {
      samples = (await get(`patients/${patient.id}/samples?limit=1000`)).items;
    } catch (exc) {
      this.message.textContent = `Could not read the samples: ${exc.message}`;
      return;
    }
    if (this.sel.patient !== patient) return; // another patient chosen meanwhile: an old answer
    this.samples = samples.sort((a, b) => b.id - a.id);
    this.renderSamples();
    const keep = this.samples.find((s) => s.id === sample);
    if (keep) await this.selectSample(keep, { reference });
    else {
      this.biopsies = [];
      this.biopsyHead.textContent = "Biopsies";
      fill(this.biopsyList, h("li", { class: "muted" }, this.samples.length
        ? "Choose a sample to see its biopsies." : "Register a sample first."));
      this.remember();
      this.changed();
    }
  }

  renderSamples() {
    fill(this.sampleList, this.samples.length ? this.samples.map((s) =>
      h("li", {}, h("button", { type: "button", class: "choice",
        "aria-pressed": String(s.id === this.sel.sample?.id),
        title: `registered ${when(s.created_at)}`,
        onclick: () => this.selectSample(s) }, `${s.label} (${s.kind})`)))
      : h("li", { class: "muted" }, "No sample registered for this patient yet."));
  }

  async selectSample(sample, { reference = null } = {}) {
    this.sel = { ...this.sel, sample, reference: null };
    this.renderSamples();
    this.notesBox.hidden = false;
    this.notesInput.value = sample.notes ?? "";
    this.notesSaved.textContent = "";
    this.biopsyHead.textContent = `Biopsies of “${sample.label}” (registered ${when(sample.created_at)})`;
    await this.reloadBiopsies({ reference });
  }

  async saveNotes(e) {
    e.preventDefault();
    const sample = this.sel.sample;
    if (!sample) return;
    try {
      const saved = await patch(`samples/${sample.id}`, { notes: this.notesInput.value });
      Object.assign(sample, saved);
      this.notesInput.value = saved.notes;
      this.notesSaved.textContent = `Saved ${when(new Date().toISOString())}.`;
    } catch (exc) {
      this.notesSaved.textContent = `Not saved: ${exc.message}`;
    }
  }

  /** Re-read the selected sample's biopsies (after an acquisition or a repositioning);
   * `reference` (an id) is chosen when given, else the one chosen before stays chosen. */
  async reloadBiopsies({ reference = null } = {}) {
    const sample = this.sel.sample;
    if (!sample) return;
    let biopsies;
    try {
      biopsies = (await get(`samples/${sample.id}/biopsies?limit=1000`)).items;
    } catch (exc) {
      this.message.textContent = exc.message;
      return;
    }
    if (this.sel.sample !== sample) return; // another sample chosen meanwhile: an old answer
    this.biopsies = biopsies.sort((a, b) => b.id - a.id);
    const refs = this.biopsies.filter((b) => b.role === "reference");
    const want = reference ?? this.sel.reference?.id;
    this.sel.reference = refs.find((b) => b.id === want) ?? null;
    this.renderBiopsies();
    this.remember();
    this.changed();
  }

  line(b, label) {
    const near = nearLimits(b, this.workspace);
    const go = h("button", { type: "button", class: "quiet small go-to-pose",
      disabled: Boolean(this.blocked), title: this.blocked || "confirmed first",
      onclick: () => goToBiopsy(this.app, b) }, "Move the robot to this pose");
    return h("div", { class: "biopsy-line", dataset: { biopsy: String(b.id) } },
      h("a", { href: `#/biopsies/${b.id}`, class: "thumb-link", title: "open the biopsy viewer" },
        h("img", { class: "thumb", alt: `${label} ${b.id}: its surface from above`,
          src: `/api/v1/biopsies/${b.id}/slices?axis=surface` })),
      h("div", { class: "biopsy-text" },
        h("span", { class: "what" }, `${label} ${b.id}`),
        h("span", {}, `acquired ${when(b.acquired_at)} by ${b.acquired_by}`),
        h("span", { class: "muted small" }, qualityWords(b)),
        near.length ? h("span", { class: "bad small near-limit-note" }, `taken near a limit: ` +
          near.map((a) => `${a.axis} ${num(Math.max(a.room, 0), a.unit === "mm" ? 2 : 1)} ${a.unit} left`).join(", ") +
          " for repositioning") : null,
        h("span", { class: "row small" }, h("a", { href: `#/biopsies/${b.id}` }, "open the viewer"),
          this.app.allows("operator") ? go : null)));
  }

  renderBiopsies() {
    const refs = this.biopsies.filter((b) => b.role === "reference");
    if (!refs.length) {
      fill(this.biopsyList, h("li", { class: "muted" },
        "No reference biopsy yet: acquire one (step 2)."));
      return;
    }
    fill(this.biopsyList, !this.sel.reference ? h("li", { class: "muted pick-hint" },
      "Choose the reference to reposition to.") : null, refs.map((ref) => {
      const ups = this.biopsies.filter((b) => b.reference_biopsy_id === ref.id);
      const chosen = ref.id === this.sel.reference?.id;
      return h("li", { class: chosen ? "chosen" : "" },
        h("label", { class: "radio" },
          h("input", { type: "radio", name: "reference", checked: chosen,
            "aria-label": `reference ${ref.id}`,
            onchange: () => {
              this.sel.reference = ref;
              this.renderBiopsies();
              this.remember();
              this.changed();
            } }),
          this.line(ref, "Reference")),
        ups.length ? h("ul", { class: "followups" }, ups.map((b) =>
          h("li", {}, this.line(b, "Follow-up")))) : null);
    }));
  }

  changed() {
    this.onSelect({ ...this.sel, biopsies: this.biopsies });
  }

  async createPatient(e) {
    e.preventDefault();
    this.message.textContent = "";
    try {
      const p = await post("patients", { external_id: this.patientInput.value.trim() });
      this.patientInput.value = "";
      this.patients.unshift(p);
      await this.selectPatient(p);
      this.app.toast(`Patient ${p.external_id} registered.`, "ok");
    } catch (exc) {
      this.message.textContent = `Could not register the patient: ${exc.message}`;
    }
  }

  async createSample(e) {
    e.preventDefault();
    this.message.textContent = "";
    if (!this.sel.patient) {
      this.message.textContent = "Choose or register a patient first.";
      return;
    }
    try {
      const s = await post(`patients/${this.sel.patient.id}/samples`,
        { label: this.labelInput.value.trim(), kind: this.kindInput.value.trim() });
      this.labelInput.value = "";
      this.kindInput.value = "";
      this.samples.unshift(s);
      await this.selectSample(s);
      this.app.toast(`Sample “${s.label}” registered.`, "ok");
    } catch (exc) {
      this.message.textContent = `Could not register the sample: ${exc.message}`;
    }
  }

  dispose() {
    this.offDevices();
    this.root.remove();
  }
}
