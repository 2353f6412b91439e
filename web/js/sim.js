// The simulator's panel (simulated devices only): put the sample back at a random or given
// pose, as a person would after taking it away, and start a new scanner session (another
// day: the simulated scanner's brightness and noise floor drawn again). Below the main flow:
// a pathologist on a real rig never sees it.

import { post } from "./api.js";
import { confirmMove } from "./dialog.js";
import { field, fill, h } from "./dom.js";
import { bound, inFormWords, outOfRange } from "./fields.js";
import { allows, num } from "./format.js";
import { remedyBox } from "./remedy.js";

const POSE_CAPTIONS = ["t x (mm)", "t y (mm)", "t z (mm)", "θu x (°)", "θu y (°)", "θu z (°)"];
const NEW_SESSION_ROUTE = "/api/v1/sim/new-session";
const LABELS = { translation_mm: "t (mm)", rotation_deg: "θu (°)", seed: "Seed",
  new_session: "Another day" };
const poseWords = (t, r) => `t = (${t.map((v) => num(v, 3)).join(", ")}) mm, ` +
  `θu = (${r.map((v) => num(v, 2)).join(", ")})°`;
/** Where the simulator's pose sits against the job's: said beside every true placement. */
const FRAME_NOTE = "the sample model's own frame in the OCT frame; a job's poses are the " +
  "controller's estimate of the sample's PCA frame, a fixed offset from it: compare " +
  "differences, not poses";

export class SimulatorPanel {
  constructor(parent, app) {
    this.app = app;
    this.message = h("div", { class: "action-message" });
    this.session = h("p", { class: "muted small sim-session" });
    this.root = h("section", { class: "panel simulator" }, h("h2", {}, "Simulator"),
      this.placementForm(), this.sessionControl(), this.message);
    this.root.hidden = true;
    parent.append(this.root);
    this.off = app.onDevices((d) => { if (d) this.setDevices(d); });
    this.loadSchema();
  }

  placementForm() {
    this.mode = h("select", { name: "mode", onchange: () => this.update() },
      // Near the chosen reference first, as a person puts a sample back (setReference): a
      // random pose anywhere in view is often beyond the robot's reach from it.
      h("option", { value: "given" }, "at a given pose"),
      h("option", { value: "random" }, "at a random pose"));
    this.seed = h("input", { name: "seed", type: "number", min: "0", step: "1", placeholder: "any" });
    this.poseInputs = ["tx", "ty", "tz", "rx", "ry", "rz"].map((n) => h("input", {
      name: n, type: "number", step: "any", oninput: (e) => { e.target.dataset.touched = "1"; } }));
    this.given = h("div", { class: "pose-inputs" },
      this.poseInputs.map((input, i) => field(POSE_CAPTIONS[i], input)));
    this.seedField = field("Seed", this.seed, "a number repeats a pose");
    this.newSession = h("input", { type: "checkbox", name: "new_session", checked: true });
    this.placeButton = h("button", { type: "submit" }, "Put the sample back");
    this.placement = h("form", { class: "action", novalidate: true, onsubmit: (e) => this.place(e) },
      h("h3", {}, "Put the sample back"),
      h("p", { class: "muted" }, "As a person would after taking the sample away: the true ",
        `placement (${FRAME_NOTE}), which only the simulator knows.`),
      h("div", { class: "row" }, field("Where", this.mode), this.seedField,
        h("label", { class: "check" }, this.newSession,
          " another day (a new scanner session)")), this.given,
      this.placeButton);
    return this.placement;
  }

  sessionControl() {
    this.sessionButton = h("button", { type: "button", class: "new-session",
      onclick: () => this.startSession() }, "Start a new scanner session");
    this.sessionBox = h("div", { class: "action session-control" }, h("h3", {}, "Scanner session"),
      h("p", { class: "muted" }, "Another day at the scanner, the sample where it is: the ",
        "simulated scanner's brightness and noise floor are drawn again."),
      this.sessionButton, this.session);
    return this.sessionBox;
  }

  /** Bounds and defaults from the API's schema; the session button where the route exists. */
  async loadSchema() {
    try {
      const api = await this.app.openapi();
      const props = api.components.schemas.PlacementRequest?.properties ?? {};
      this.poseInputs.forEach((input, i) => bound(input, props[i < 3 ? "translation_mm" : "rotation_deg"]));
      bound(this.seed, props.seed);
      if (typeof props.new_session?.default === "boolean") this.newSession.checked = props.new_session.default;
      this.hasSessionRoute = Boolean(api.paths?.[NEW_SESSION_ROUTE]);
    } catch {
      this.hasSessionRoute = false; // the placement's own "another day" still starts one
    }
    this.update();
  }

  setDevices(d) {
    const first = !this.devices;
    this.devices = d;
    if (first) { // a given pose starts in the middle of the view
      const [fx, fy, fz] = d.grid.fov_mm;
      this.poseInputs.forEach((input, i) => {
        if (!input.dataset.touched) input.value = num([fx / 2, fy / 2, fz / 3, 0, 0, 0][i], 3);
      });
    }
    this.update();
  }

  /** A given pose starts near the chosen reference: its estimate plus 0.3 mm and 2° on each
   * axis, taken as the sample model's true placement (another frame: ~0.4 mm, ~5° off). */
  setReference(ref) {
    if (!ref) return;
    this.poseInputs.forEach((input, i) => {
      if (!input.dataset.touched) input.value = num(ref.pose[i] + (i < 3 ? 0.3 : 2), 3);
    });
  }

  update() {
    const d = this.devices;
    this.root.hidden = !(d?.scanner.simulated);
    const why = !allows(this.app.session.role, "operator") ? "needs the operator role"
      : d?.busy ? `the rig is busy: ${d.busy}` : "";
    for (const b of [this.placeButton, this.sessionButton]) {
      b.disabled = Boolean(why);
      b.title = why;
    }
    this.given.hidden = this.mode.value !== "given";
    this.seedField.hidden = this.mode.value !== "random";
    this.sessionBox.hidden = !this.hasSessionRoute;
  }

  async busy(button, text, work, key) {
    const label = button.textContent;
    button.disabled = true;
    button.textContent = text;
    fill(this.message);
    this.app.dismiss(key);
    try {
      await work();
    } catch (exc) {
      fill(this.message, remedyBox(this.app, { text: inFormWords(exc.message, LABELS),
        kind: exc.problem?.type ?? "", heading: "Failed" }));
    } finally {
      button.textContent = label;
      this.app.refreshDevices();
      this.update();
    }
  }

  async place(e) {
    e.preventDefault();
    const random = this.mode.value === "random";
    const wrong = (random ? [[this.seed, "Seed", ""]] : this.poseInputs.map((input, i) =>
      [input, POSE_CAPTIONS[i].replace(/ \(.*\)$/, ""), i < 3 ? "mm" : "°"]))
      .map(([input, label, unit]) => outOfRange(input, label, unit)).filter(Boolean);
    if (wrong.length) {
      fill(this.message, h("div", { class: "remedy form-refused", role: "alert" },
        h("p", {}, h("strong", {}, "Not sent: "), `${wrong.join("; ")}.`)));
      return null;
    }
    const body = random
      ? { random: true, ...(this.seed.value !== "" ? { seed: Number(this.seed.value) } : {}) }
      : { translation_mm: this.poseInputs.slice(0, 3).map((i) => Number(i.value)),
        rotation_deg: this.poseInputs.slice(3).map((i) => Number(i.value)) };
    body.new_session = this.newSession.checked;
    const go = await confirmMove({
      title: "Put the sample back?",
      lines: ["The simulator takes the sample off the mount and puts it back, as a person would: " +
        "the sample moves (the robot does not)."],
      pairs: [["True placement", random ? "a random pose" + (body.seed !== undefined ? ` (seed ${body.seed})` : "")
        : poseWords(body.translation_mm, body.rotation_deg)], ["Frame", FRAME_NOTE]],
      confirm: "Put the sample back",
    });
    if (!go) return null;
    return this.busy(this.placeButton, "Placing…", async () => {
      const p = await post("sim/placement", body);
      this.app.toast(`Sample put back. True placement (simulator only; ${FRAME_NOTE}): ` +
        `${poseWords(p.translation_mm, p.rotation_deg)}.`, "ok", { key: "placement" });
      this.sessionWords(p);
    }, "placement");
  }

  sessionWords(p) {
    if (!Number.isFinite(p?.session_brightness_db)) return;
    fill(this.session, `This session: brightness ${num(p.session_brightness_db, 1)} dB, ` +
      `noise floor ${num(p.session_noise_floor_db, 1)} dB (against the simulator's nominal).`);
  }

  async startSession() {
    return this.busy(this.sessionButton, "Starting…", async () => {
      const r = await post(NEW_SESSION_ROUTE.replace("/api/v1/", ""), {});
      this.sessionWords(r);
      this.app.toast("A new scanner session started: the next scans are of another day.", "ok",
        { key: "session" });
    }, "session");
  }

  dispose() {
    this.off();
    this.root.remove();
  }
}

