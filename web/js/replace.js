// A job that ended with the sample beyond the robot's reach carries a remedy a person can
// follow (job.remedy: kind "replace_sample", the turn and shift in the scanner's frame, the
// words): shown as the words and a picture on the en-face view's axes (x right, y down, so a
// positive turn about z is clockwise on screen, as SVG's rotate() is). A job whose sample a
// cover's reflection blanked carries one too (kind "tilt_cover": tilt the cover, in words).

import { h } from "./dom.js";

const SVG = "http://www.w3.org/2000/svg";
const PX_PER_MM = 14; // the picture's scale; a shift is drawn at most 3 mm long
const MAX_MM = 3;

function s(tag, attrs = {}, ...children) {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, String(v));
  el.append(...children);
  return el;
}

/** An outline with a nose, so that its turn shows (centred on the origin). */
function outline(cls) {
  return s("path", { class: cls, d: "M -30 -16 L 22 -16 L 34 0 L 22 16 L -30 16 Z" });
}

/** The picture: where the sample is now (dashed) and where a hand should put it (solid). */
export function replacePicture(remedy) {
  const turn = -(remedy.rotation_deg?.[2] ?? 0); // what it is turned by now, relative to the goal
  const [tx, ty] = remedy.translation_mm ?? [0, 0];
  const len = Math.hypot(tx, ty);
  const k = len > MAX_MM ? MAX_MM / len : 1;
  const [dx, dy] = [-tx * k * PX_PER_MM, -ty * k * PX_PER_MM]; // now = goal − shift
  const svg = s("svg", { viewBox: "-90 -70 180 140", class: "replace-picture", role: "img",
    "aria-label": remedy.words ?? "put the sample back by hand" },
  s("title", {}, remedy.words ?? ""),
  s("line", { class: "axis", x1: -85, y1: -50, x2: -62, y2: -50 }),
  s("text", { class: "axis-label", x: -58, y: -47 }, "x"),
  s("line", { class: "axis", x1: -85, y1: -50, x2: -85, y2: -27 }),
  s("text", { class: "axis-label", x: -88, y: -17 }, "y"),
  s("g", { transform: `translate(${dx} ${dy}) rotate(${turn})` }, outline("now")),
  s("g", {}, outline("goal")),
  s("text", { class: "legend", x: -86, y: 64 }, "dashed: now · solid: put it here"));
  return svg;
}

/** The box: what the robot cannot do, what the person does, and the picture. */
export function replaceBox(remedy) {
  return h("div", { class: "remedy replace", role: "alert", dataset: { remedy: "replace" } },
    h("p", {}, h("strong", {}, "Put the sample back by hand: "), `${remedy.words}.`),
    h("p", { class: "muted" }, `The robot cannot correct this from here: its motion would ` +
      `leave ${remedy.why}. Then start the repositioning again; the robot does the rest.`),
    replacePicture(remedy));
}

/** A cover's reflection blanks the sample: what the cover does, and how a hand tilts it. */
export function tiltBox(remedy) {
  return h("div", { class: "remedy replace", role: "alert", dataset: { remedy: "tilt-cover" } },
    h("p", {}, h("strong", {}, "Tilt the cover: "), `${remedy.words}.`),
    h("p", { class: "muted" }, `The scanner cannot see the sample: ${remedy.why}. Keep the ` +
      "cover so for every follow-up; the robot does the rest."));
}
