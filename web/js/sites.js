// Marked sites (issue 23): on the biopsy viewer a click on the reference's en-face view marks
// a site (a disc: its label and radius asked for), the sites are drawn as circles over it and
// listed with a Delete; the reposition form offers them (a repositioning weighted to one
// reports its estimated TRE there). The en-face image spans the scanned field exactly
// (x right, y down, at physical aspect), so a click's place in the image is its place in mm.

import { del, get, post } from "./api.js";
import { h } from "./dom.js";
import { num } from "./format.js";

const SVG = "http://www.w3.org/2000/svg";
const EN_FACE = new Set(["surface", "enface"]);

function svg(tag, attrs = {}) {
  const el = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) el.setAttribute(k, String(v));
  return el;
}

/**
 * The sites of reference ``biopsy`` over its figure (``figure.img`` inside its frame):
 * circles en face, a list below with Delete (``canMark``: an operator's console), and a
 * click on the en-face image that marks one. Returns { el, setView(axis), refresh() }.
 */
export function mountSites(figure, biopsy, grid, { canMark, onError = () => {} }) {
  const [fx, fy] = grid.fov_mm;
  const overlay = svg("svg", { class: "site-overlay", viewBox: `0 0 ${fx} ${fy}`,
    preserveAspectRatio: "none", "aria-hidden": "true" });
  const holder = figure.img.parentElement;
  holder.classList.add("has-sites");
  // Over the image alone (not its depth scale): a wrapper the size of the image.
  const wrap = h("div", { class: "site-wrap" });
  holder.insertBefore(wrap, figure.img);
  wrap.append(figure.img, overlay);
  const list = h("ul", { class: "site-list" });
  const hint = h("p", { class: "muted small" }, canMark
    ? "Click the en-face view to mark a site (a disc the repositioning can be weighted to)."
    : "Sites marked on this reference:");
  const el = h("section", { class: "sites", dataset: { biopsy: String(biopsy.id) } },
    h("h3", {}, "Marked sites"), hint, list);
  let sites = [];
  let view = "surface";

  function draw() {
    overlay.replaceChildren(...sites.map((s) => {
      const g = svg("g", { "data-site": s.id });
      g.append(svg("circle", { cx: s.center_mm[0], cy: s.center_mm[1], r: s.radius_mm,
        class: "site-circle", "vector-effect": "non-scaling-stroke" }));
      return g;
    }));
    overlay.style.display = EN_FACE.has(view) ? "" : "none";
    list.replaceChildren(...(sites.length ? sites.map((s) => h("li", { dataset: { site: String(s.id) } },
      h("strong", {}, s.label), ` · centre (${num(s.center_mm[0], 3)}, ${num(s.center_mm[1], 3)}) mm`,
      ` · radius ${num(s.radius_mm, 3)} mm · by ${s.created_by} `,
      canMark ? h("button", { type: "button", class: "small",
        "aria-label": `Delete site ${s.label}`, onclick: () => remove(s) }, "Delete") : null))
      : [h("li", { class: "muted" }, "none yet")]));
  }

  async function refresh() {
    try {
      sites = await get(`biopsies/${biopsy.id}/sites`);
      draw();
    } catch (exc) {
      onError(`Could not read the sites: ${exc.message}`);
    }
  }

  async function remove(site) {
    if (!window.confirm(`Delete site “${site.label}”?`)) return;
    try {
      await del(`biopsies/${biopsy.id}/sites/${site.id}`);
    } catch (exc) {
      onError(`Could not delete the site: ${exc.message}`);
    }
    await refresh();
  }

  async function mark(e) {
    if (!canMark || !EN_FACE.has(view)) return;
    const box = figure.img.getBoundingClientRect();
    const x = ((e.clientX - box.left) / box.width) * fx;
    const y = ((e.clientY - box.top) / box.height) * fy;
    const label = window.prompt(`Mark a site at (${num(x, 3)}, ${num(y, 3)}) mm: its label`, "site");
    if (label === null || !label.trim()) return;
    const radius = Number(window.prompt("Its radius (mm, 0.05–2)", "0.5"));
    if (!Number.isFinite(radius)) return;
    try {
      await post(`biopsies/${biopsy.id}/sites`, {
        label, center_mm: [Number(x.toFixed(4)), Number(y.toFixed(4))], radius_mm: radius });
    } catch (exc) {
      onError(`Could not mark the site: ${exc.message}`);
    }
    await refresh();
  }

  figure.img.addEventListener("click", mark);
  if (canMark) figure.img.classList.add("markable");
  refresh();
  return {
    el,
    refresh,
    setView(axis) {
      view = axis;
      figure.img.classList.toggle("markable", canMark && EN_FACE.has(view));
      draw();
    },
  };
}

/** The reposition form's site choice: none, or one of the reference's sites. */
export function siteSelect() {
  const select = h("select", { name: "site_id" }, h("option", { value: "" }, "none: the whole sample"));
  let asked = null;
  return {
    el: select,
    /** The chosen reference's sites as the options (kept: the choice, where it still is). */
    async load(reference) {
      asked = reference?.id ?? null;
      const keep = select.value;
      const sites = reference ? await get(`biopsies/${reference.id}/sites`).catch(() => []) : [];
      if (asked !== (reference?.id ?? null)) return; // another reference was chosen since
      select.replaceChildren(h("option", { value: "" }, "none: the whole sample"),
        ...sites.map((s) => h("option", { value: String(s.id) },
          `${s.label} (${num(s.radius_mm, 2)} mm)`)));
      select.value = sites.some((s) => String(s.id) === keep) ? keep : "";
    },
    /** The request's ``site_id`` (null: none). */
    value() {
      return select.value === "" ? null : Number(select.value);
    },
  };
}
