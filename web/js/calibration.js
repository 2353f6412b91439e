// The calibration page (#/calibration, admin): run the rig's hand-eye calibration, follow
// its progress, read its residual per pose, and apply the result after a confirmation.
// The form's bounds and defaults are the API's (OpenAPI: CalibrationRequest).

import { get, post } from "./api.js";
import { confirmMove } from "./dialog.js";
import { field, fill, h } from "./dom.js";
import { bound, inFormWords, outOfRange } from "./fields.js";
import { num, sentence, when } from "./format.js";

const URL = "admin/calibration";
const APPLY_ROUTE = "/api/v1/admin/calibration/apply";
const POLL_MS = 1000;
const FIELDS = [
  ["n_motions", "Motions", ""],
  ["step_deg", "Turn of each motion", "°"],
  ["step_mm", "Shift of each motion", "mm"],
];
const LABELS = { n_motions: "Motions", step_deg: "Turn of each motion", step_mm: "Shift of each motion",
  method: "Method" };

const fmt = (v, d) => (Number.isFinite(v) ? num(v, d) : "–");

export function mountCalibration(container, app) {
  const inputs = {};
  const method = h("select", { name: "method" });
  const runButton = h("button", { type: "submit", class: "primary" }, "Run the calibration");
  const message = h("div", { class: "action-message" });
  const bar = h("progress", { class: "rig-progress", max: "1", value: "0", "aria-label": "calibration progress" });
  const progress = h("p", { class: "status-time" });
  const outcome = h("div", { class: "calibration-result" });
  const form = h("form", { class: "action", novalidate: true, onsubmit: (e) => run(e) },
    h("div", { class: "row" }, FIELDS.map(([name, caption, unit]) => {
      inputs[name] = h("input", { name, type: "number", step: "any" });
      return field(unit ? `${caption} (${unit})` : caption, inputs[name]);
    }), field("Method", method)), runButton);
  const root = h("section", { class: "panel calibration" }, h("h1", {}, "Hand-eye calibration"),
    h("p", { class: "muted" }, "The hexapod turns the sample through small motions about ",
      "different axes and comes back; from the scans the console finds where the scanner sits ",
      "against the robot's base. Keep the sample on the platform and in view. A result is used ",
      "only once you apply it."),
    app.allows("admin") ? form : h("p", { class: "error" }, "The calibration needs the admin role."),
    message, bar, progress, outcome);
  bar.hidden = true;
  container.append(root);
  let timer = null;
  let api = null;

  (async () => {
    try {
      api = await app.openapi();
      const props = api.components.schemas.CalibrationRequest?.properties ?? {};
      for (const [name, input] of Object.entries(inputs)) {
        bound(input, props[name]);
        if (props[name]?.default !== undefined) input.value = String(props[name].default);
      }
      fill(method, (props.method?.enum ?? ["park"]).map((m) => h("option", { value: m }, m)));
      method.value = props.method?.default ?? method.value;
    } catch (exc) {
      fill(message, h("p", { class: "error" }, `Could not read the API's defaults: ${exc.message}`));
    }
    if (app.allows("admin")) poll();
  })();

  async function run(e) {
    e.preventDefault();
    const wrong = FIELDS.map(([name, caption, unit]) => outOfRange(inputs[name], caption, unit)).filter(Boolean);
    if (wrong.length) {
      fill(message, h("div", { class: "remedy form-refused", role: "alert" },
        h("p", {}, h("strong", {}, "Not sent: "), `${wrong.join("; ")}.`)));
      return;
    }
    const body = { method: method.value, apply: false };
    for (const [name, input] of Object.entries(inputs)) if (input.value !== "") body[name] = Number(input.value);
    const go = await confirmMove({
      title: "Run the hand-eye calibration?",
      lines: [`The hexapod moves through ${body.n_motions ?? "its"} small motions and back to where it ` +
        "started. Nothing else can use the rig meanwhile; the emergency stop halts it at any time."],
      confirm: "Run the calibration",
    });
    if (!go) return;
    await start(body);
  }

  async function start(body) {
    fill(message);
    app.dismiss("calibration");
    try {
      await post(URL, body);
      poll();
    } catch (exc) {
      fill(message, h("div", { class: "remedy", role: "alert" },
        h("p", {}, h("strong", {}, "Could not start: "), sentence(inFormWords(exc.message, LABELS)))));
    }
  }

  async function poll() {
    clearTimeout(timer);
    let r;
    try {
      r = await get(URL);
    } catch (exc) {
      if (exc.status === 404) fill(progress, "No calibration has run since the server started.");
      else fill(progress, `Could not read the calibration: ${exc.message}`);
      return;
    }
    show(r);
    if (r.state === "running") timer = setTimeout(poll, POLL_MS);
  }

  function show(r) {
    root.dataset.state = r.state;
    bar.hidden = false;
    bar.value = r.state === "running" ? r.progress : 1;
    runButton.disabled = r.state === "running";
    fill(progress, r.state === "running"
      ? `Running: ${Math.round(100 * r.progress)} % · ${r.step || "starting"}`
      : r.state === "succeeded" ? `Finished ${when(r.ended_at)}${r.applied ? " · applied" : " · not applied yet"}.`
        : `Failed: ${sentence(r.error ?? "")}`);
    fill(outcome, r.result ? resultView(r) : null);
  }

  function resultView(r) {
    const res = r.result;
    const truth = Number.isFinite(res.rotation_error_deg)
      ? `Against the simulator's truth: ${fmt(res.rotation_error_deg, 3)}° and ${fmt(res.translation_error_um, 1)} µm off.`
      : null;
    const applyButton = h("button", { type: "button", class: "primary apply-calibration",
      disabled: r.applied, onclick: () => apply(r) },
    r.applied ? "Applied" : "Apply this calibration");
    return [
      h("p", { class: "big-status", dataset: { state: r.applied ? "converged" : "settled" } },
        `Residual ${fmt(res.residual_um, 1)} µm and ${fmt(res.rotation_residual_deg, 3)}° ` +
        `(largest ${fmt(res.max_residual_um, 1)} µm) over ${res.n_motions} motions`),
      truth ? h("p", {}, truth) : null,
      h("p", { class: "muted small" }, `Method ${res.method}; ${fmt(res.rig_time_s, 1)} s of rig time.`),
      h("div", { class: "row" }, applyButton),
      h("table", { class: "calibration-poses" },
        h("caption", {}, "Each pose's residual: how far the solved calibration leaves the scan's " +
          "estimate from the robot's motion (a pose left out of the solve has none)."),
        h("thead", {}, h("tr", {}, ["pose", "shift (mm)", "turn (°)", "surface points", "ICP fit",
          "residual (µm)", "residual (°)"].map((c) => h("th", {}, c)))),
        h("tbody", {}, (res.motions ?? []).map((m, i) => h("tr", {},
          h("td", {}, String(i)),
          h("td", {}, (m.translation_mm ?? []).map((v) => fmt(v, 2)).join(", ")),
          h("td", {}, (m.rotation_deg ?? []).map((v) => fmt(v, 1)).join(", ")),
          h("td", {}, String(m.n_points ?? "–")),
          h("td", {}, Number.isFinite(m.icp_fitness) ? `${Math.round(100 * m.icp_fitness)} %` : "–"),
          h("td", {}, fmt(m.residual_um, 1)),
          h("td", {}, fmt(m.residual_deg, 3)))))),
    ];
  }

  async function apply(r) {
    const separate = Boolean(api?.paths?.[APPLY_ROUTE]);
    const go = await confirmMove({
      title: "Apply this calibration?",
      lines: ["From now on the controller uses this calibration to turn the scanner's estimates " +
        "into robot motions; it is written into the rig file where the rig has one.",
      separate ? "" : "This server applies a result only as a run ends: the calibration runs again " +
        "(the hexapod moves) and its new result is applied."].filter(Boolean),
      pairs: [["Residual", `${fmt(r.result.residual_um, 1)} µm, ${fmt(r.result.rotation_residual_deg, 3)}°`]],
      confirm: "Apply",
    });
    if (!go) return;
    if (!separate) {
      await start({ ...r.request, apply: true });
      return;
    }
    try {
      await post(APPLY_ROUTE.replace("/api/v1/", ""), {});
      app.toast("The calibration is applied.", "ok", { key: "calibration" });
      poll();
    } catch (exc) {
      app.toast(`Could not apply the calibration: ${exc.message}`, "error", { key: "calibration" });
    }
  }

  return () => {
    clearTimeout(timer);
    container.replaceChildren();
  };
}
