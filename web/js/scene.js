// The 3D view: the viser scene, served by the app under /viewer/ (same origin, the session
// cookie admits it), in an iframe, its camera framed by the server.

import { get } from "./api.js";
import { h } from "./dom.js";
import { num } from "./format.js";

const LEGEND = [
  ["swatch-reference", "reference cloud"],
  ["swatch-live", "live cloud"],
  ["swatch-followup", "follow-up, by distance to the reference (purple: unchanged → yellow: far)"],
];
const FOLLOWUP = 2;

/** The follow-up's legend in µm (its comparison's colour scale), or hidden (null). */
export function setFollowupLegend(panel, comparison) {
  const li = panel?.querySelector("li[data-legend=followup]");
  if (!li) return;
  li.hidden = !comparison;
  if (!comparison) return;
  const top = 1000 * comparison.colour_scale_mm;
  li.lastChild.textContent = `follow-up ${comparison.biopsy_id}, by distance to reference ` +
    `${comparison.reference_biopsy_id}: purple 0 µm (unchanged) → yellow ${num(top, 1)} µm or more`;
  li.dataset.scaleUm = String(top);
}

/** The legend as the server's scene is now: the scene outlives the page, so a console opened
 * (or reloaded) after a job drew its follow-up asks which one is shown and its scale. */
export async function syncFollowupLegend(panel) {
  try {
    const { biopsy_id: id } = await get("scene/followup");
    setFollowupLegend(panel, id ? await get(`biopsies/${id}/comparison`) : null);
  } catch {
    // no answer: the legend stays as it was (the plots and tables still tell the story)
  }
}

/** A panel with the scene. */
export function scenePanel() {
  // The server frames the camera (on the reference cloud once there is one, else on the
  // field of view): the same view here as at /viewer/, and "Reset View" goes back to it.
  const note = h("p", { class: "muted small" });
  const frame = h("iframe", { class: "scene", src: "/viewer/", title: "3D view of the rig",
    loading: "lazy" });
  frame.addEventListener("load", () => {
    // Same origin: if the proxy answered a problem instead of viser's page, say so.
    const doc = frame.contentDocument;
    if (doc && !doc.getElementById("root")) {
      note.textContent = "The 3D view is off on this server (started without viser).";
      frame.hidden = true;
    }
  });
  const panel = h("section", { class: "panel scene-panel" }, h("h2", {}, "3D view"), frame,
    h("ul", { class: "legend" }, LEGEND.map(([cls, text], i) =>
      h("li", { dataset: { legend: cls.replace("swatch-", "") }, hidden: i === FOLLOWUP },
        h("span", { class: `swatch ${cls}` }), text))),
    h("p", { class: "muted small" }, "The reference cloud is the running job's, else the rig's ",
      "newest reference (none before the first is acquired). Also shown: the OCT field of view ",
      "(box), the reference and current sample frames (axes) and the platform. Drag to turn, ",
      "scroll to zoom; Reset View frames the reference."),
    note);
  syncFollowupLegend(panel);
  return panel;
}
