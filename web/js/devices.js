// The devices panel: scanner and hexapod (simulated or real, connected, fault), the scan
// grid, the robot's axes as the hexapod reports them with how close each is to its travel
// limit, home and jog (each confirmed), and what holds the rig. Fed by GET /devices.
// A fault and its Clear button are in the banner at the top of every page, not here.

import { facts, fill, h } from "./dom.js";
import { bound, outOfRange } from "./fields.js";
import { num } from "./format.js";
import { homeRobot, jog, moveBlocked } from "./robot.js";

function deviceLine(d) {
  const kind = d.simulated ? "simulated" : "real";
  const link = d.connected ? "connected" : "NOT connected";
  const name = d.name === kind ? "" : `${d.name} · `; // the simulators are named "simulated"
  return h("span", { class: d.connected && !d.fault ? "ok" : "bad" },
    `${name}${kind} · ${link}`, d.fault ? ` · FAULT (see the banner at the top)` : "");
}

const unit = (a) => (a.unit === "mm" ? "mm" : "°");
const digits = (a) => (a.unit === "mm" ? 2 : 1);

/** One row per axis: position, a gauge of where it sits in its range, the room left. */
function workspaceTable(workspace) {
  return h("table", { class: "workspace" },
    h("caption", {}, "Robot axes as the hexapod reports them, and their room to the limits"),
    h("thead", {}, h("tr", {}, ["axis", "position", "within its range", "room"].map((c) => h("th", {}, c)))),
    h("tbody", {}, workspace.map((a) => h("tr", { dataset: { axis: a.axis, near: a.near_limit ? "1" : "" },
      class: a.near_limit ? "near" : "" },
    h("th", { scope: "row" }, a.axis),
    h("td", {}, `${num(a.position, a.unit === "mm" ? 3 : 2)} ${unit(a)}`),
    h("td", { class: "gauge" }, h("meter", { min: String(a.min), max: String(a.max),
      value: String(a.position), low: String(a.min + 0.1 * (a.max - a.min)),
      high: String(a.max - 0.1 * (a.max - a.min)), optimum: String((a.min + a.max) / 2),
      title: `${a.min} to ${a.max} ${unit(a)}`,
      "aria-label": `${a.axis} within ${a.min} to ${a.max} ${unit(a)}` })),
    h("td", { class: a.near_limit ? "bad" : "" },
      `${num(a.room, digits(a))} ${unit(a)}${a.near_limit ? " · near" : ""}`)))));
}

export class DevicesPanel {
  constructor(parent, app) {
    this.app = app;
    this.body = h("div", { class: "devices-body" }, h("p", { class: "muted" }, "Reading the devices…"));
    this.message = h("p", { class: "error", role: "alert" });
    this.controls = this.robotControls();
    this.root = h("section", { class: "panel devices" }, h("h2", {}, "Devices"), this.body,
      this.controls, this.message);
    parent.append(this.root);
    this.off = app.onDevices((d, err) => this.update(d, err));
    this.boundJog();
  }

  robotControls() {
    this.homeButton = h("button", { type: "button", class: "home-robot", onclick: () => homeRobot(this.app) },
      "Home the robot");
    this.jogDof = h("select", { name: "jog_dof", "aria-label": "jog along", onchange: () => this.boundJog() },
      ["t x (mm)", "t y (mm)", "t z (mm)", "θu x (°)", "θu y (°)", "θu z (°)"].map((t, k) =>
        h("option", { value: String(k) }, t)));
    this.jogStep = h("input", { name: "jog_step", type: "number", step: "any", value: "0.1",
      "aria-label": "jog step", oninput: () => this.jogStep.removeAttribute("aria-invalid") });
    this.jogWhy = h("p", { class: "error jog-why", role: "alert" });
    const jogBy = (sign) => {
      // Refused here in the form's words (the API bounds a jog: the field says so first).
      const k = Number(this.jogDof.value);
      const why = outOfRange(this.jogStep, "Jog step", k < 3 ? "mm" : "°");
      this.jogStep.toggleAttribute("aria-invalid", Boolean(why));
      this.jogWhy.textContent = why ? `${why}.` : "";
      if (!why) jog(this.app, k, sign * Number(this.jogStep.value));
    };
    this.jogMinus = h("button", { type: "button", class: "jog", onclick: () => jogBy(-1) }, "Jog −");
    this.jogPlus = h("button", { type: "button", class: "jog", onclick: () => jogBy(1) }, "Jog +");
    return h("div", { class: "robot-controls" },
      h("div", { class: "row" }, this.homeButton),
      h("div", { class: "row jog-row" },
        h("label", { class: "field" }, h("span", { class: "caption" }, "Jog along"), this.jogDof),
        h("label", { class: "field" }, h("span", { class: "caption" }, "Jog step (mm or °)"), this.jogStep),
        this.jogMinus, this.jogPlus), this.jogWhy);
  }

  /** The jog step bounded as the API's JogRequest bounds the chosen DoF (mm or °). */
  async boundJog() {
    try {
      this.jogProps ??= (await this.app.openapi()).components.schemas.JogRequest.properties;
    } catch {
      return; // unbounded here: the API still refuses, in words
    }
    const k = Number(this.jogDof.value);
    bound(this.jogStep, this.jogProps[k < 3 ? "translation_mm" : "rotation_deg"], { symmetric: true });
  }

  update(d, err) {
    if (err) {
      this.message.textContent = `Devices: ${err.message}`;
      return;
    }
    this.message.textContent = "";
    const near = (d.robot?.workspace || []).filter((a) => a.near_limit);
    fill(this.body,
      facts([
        ["Scanner", deviceLine(d.scanner)],
        ["Hexapod", deviceLine(d.hexapod)],
        ["Rig", h("span", { class: d.busy ? "busy" : "ok", dataset: { busy: d.busy ? "1" : "" } },
          d.busy ? `busy: ${d.busy}` : "idle")],
        d.sample ? ["Sample on the mount", `${d.sample} (simulator)`] : null,
        ["Scan grid", `${d.grid.preset}: ${d.grid.shape.join(" × ")} voxels of ` +
          `${d.grid.voxel_size_um.map((v) => num(v, 1)).join(" × ")} µm`],
        ["Field of view", `${d.grid.fov_mm.map((v) => num(v, 2)).join(" × ")} mm`],
      ]),
      workspaceTable(d.robot?.workspace || []),
      h("p", { class: near.length ? "bad room" : "ok room", dataset: { nearLimit: near.length ? "1" : "" } },
        near.length ? `${near.map((a) => a.axis).join(", ")} near a limit: home the robot before the next job`
          : "Every axis has room to move."));
    const why = moveBlocked(this.app, d);
    for (const b of [this.homeButton, this.jogMinus, this.jogPlus]) {
      b.disabled = Boolean(why);
      b.title = why || (b === this.homeButton
        ? "every axis back to 0 (the sample moves with the platform)" : "a small step; confirmed first");
    }
    this.controls.hidden = !this.app.allows("operator");
  }

  dispose() {
    this.off();
    this.root.remove();
  }
}
