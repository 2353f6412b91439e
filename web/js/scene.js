// The 3D view: the viser scene, served by the app under /viewer/ (same origin, the session
// cookie admits it), in an iframe, its camera aimed at the OCT field of view.

import { h } from "./dom.js";

const LEGEND = [
  ["swatch-reference", "reference cloud"],
  ["swatch-live", "live cloud"],
  ["swatch-followup", "follow-up, by distance to the reference (dark: unchanged → yellow: far)"],
];

/** A panel with the scene; `fov_mm` (x, y, z) aims the camera (z points down). */
export function scenePanel(fov_mm) {
  const [fx, fy, fz] = fov_mm ?? [8, 9, 3.5];
  const look = [fx / 2, fy / 2, fz / 2];
  const eye = [fx / 2 - 0.4 * fx, fy / 2 - 0.5 * fy, -0.8 * Math.max(fx, fy)];
  const q = new URLSearchParams({
    initialCameraPosition: eye.map((v) => v.toFixed(2)).join(","),
    initialCameraLookAt: look.map((v) => v.toFixed(2)).join(","),
    initialCameraUp: "0,0,-1",
  });
  const note = h("p", { class: "muted small" });
  const frame = h("iframe", { class: "scene", src: `/viewer/?${q}`, title: "3D view of the rig",
    loading: "lazy" });
  frame.addEventListener("load", () => {
    // Same origin: if the proxy answered a problem instead of viser's page, say so.
    const doc = frame.contentDocument;
    if (doc && !doc.getElementById("root")) {
      note.textContent = "The 3D view is off on this server (started without viser).";
      frame.hidden = true;
    }
  });
  return h("section", { class: "panel scene-panel" }, h("h2", {}, "3D view"), frame,
    h("ul", { class: "legend" }, LEGEND.map(([cls, text]) =>
      h("li", {}, h("span", { class: `swatch ${cls}` }), text))),
    h("p", { class: "muted small" }, "Also shown: the OCT field of view (box), the reference and ",
      "current sample frames (axes) and the platform. Drag to turn, scroll to zoom."),
    note);
}
