// The biopsy viewer: a reference and its follow-up side by side, the same slice of both at
// one slider's position (B-scans x–z or y–z, or en face), rendered by the server at their
// physical aspect with a µm scale bar and the grey level's dB scale beside them; the
// follow-up laid on the reference by the residual pose (overlay or difference, the pose
// stated); its surface coloured by the distance to the reference, with the legend in µm.

import { get } from "./api.js";
import { facts, field, fill, h } from "./dom.js";
import { degrees, micrometres, num, qualityWords, when } from "./format.js";
import { mountSites } from "./sites.js";

// axis (the API's): what it shows, the axis it steps along (index into shape, null: no
// slider), its name, and whether depth runs down the image (then a depth axis in mm).
const VIEWS = {
  surface: { label: "Surface from above (en face)", along: null, name: "surface", depth: false },
  y: { label: "B-scan x–z (along the fast axis)", along: 1, name: "y", depth: true },
  x: { label: "B-scan y–z (along the slow axis)", along: 0, name: "x", depth: true },
  enface: { label: "En face x–y (at a depth)", along: 2, name: "depth z", depth: false },
};
/** The depth index of a biopsy's surface: its estimated pose's depth (the cloud's centroid). */
const surfaceIndex = (b, grid) => Math.min(grid.shape[2] - 1,
  Math.max(0, Math.floor(b.T_oct_sample[2][3] / pitchMm(grid, 2))));
const DEBOUNCE_MS = 120;

function pitchMm(grid, along) {
  return grid.voxel_size_um[along] / 1000;
}

export function mountBiopsy(container, app, { id }) {
  const abort = new AbortController();
  const signal = abort.signal;
  const message = h("p", { class: "error", role: "alert" });
  const loading = h("p", { class: "muted" }, "Loading…");
  const root = h("section", { class: "panel viewer" }, h("h2", {}, `Biopsy ${id}`), loading,
    message);
  container.append(root);
  let timer = null;

  (async () => {
    try {
      const biopsy = await get(`biopsies/${id}`, { signal });
      const reference = biopsy.role === "reference" ? biopsy
        : await get(`biopsies/${biopsy.reference_biopsy_id}`, { signal });
      const all = (await get(`samples/${reference.sample_id}/biopsies?limit=1000`, { signal })).items;
      const followups = all.filter((b) => b.reference_biopsy_id === reference.id);
      const chosen = biopsy.role === "reference" ? followups[0] ?? null : biopsy;
      await render(reference, followups, chosen);
    } catch (exc) {
      if (exc.name !== "AbortError") {
        loading.remove(); // it is not loading any more: the message says why
        message.textContent = exc.message;
      }
    }
  })();

  async function render(reference, followups, initial) {
    const grids = new Map();
    const gridOf = async (b) => {
      if (!grids.has(b.id)) grids.set(b.id, await get(`biopsies/${b.id}/grid`, { signal }));
      return grids.get(b.id);
    };
    const refGrid = await gridOf(reference);
    let followup = initial;
    const axis = h("select", { name: "axis" },
      Object.entries(VIEWS).map(([value, v]) => h("option", { value }, v.label)));
    const slider = h("input", { type: "range", name: "position", min: "0", step: "1",
      "aria-label": "slice position" });
    const where = h("output", { class: "position" });
    const pick = h("select", { name: "followup", disabled: followups.length < 2 },
      followups.length ? followups.map((b) => h("option", { value: String(b.id) },
        `follow-up ${b.id} (${when(b.acquired_at)})`)) : h("option", {}, "no follow-up yet"));
    if (followup) pick.value = String(followup.id);
    const figRef = figure("Reference", reference, refGrid);
    const sites = mountSites(figRef, reference, refGrid, { canMark: app.allows("operator"),
      onError: (m) => { message.textContent = m; } });
    const figFu = followup ? figure("Follow-up", followup, await gridOf(followup)) : null;
    const empty = h("figure", { class: "slice" }, h("figcaption", {}, "Follow-up"),
      h("p", { class: "muted" }, "No follow-up of this reference yet: reposition to it first."));
    const stats = h("div", { class: "comparison" });
    // "slices": the two figures share their rows (caption, image, …), so that a caption
    // that wraps on one side does not push its image below the other's.
    const pair = h("div", { class: "pair slices" }, figRef.el, figFu ? figFu.el : empty);
    const overlay = compareFigure(refGrid);
    const distance = distanceFigure();
    const heading = h("h2", {});
    const title = () => {
      heading.textContent = `Biopsy viewer: reference ${reference.id}` +
        (followup ? ` and follow-up ${followup.id}` : "");
    };
    title();
    fill(root, heading,
      h("div", { class: "row controls" }, field("View", axis), field("Follow-up", pick),
        h("label", { class: "field grow" }, h("span", { class: "caption" }, "Position"), slider, where)),
      pair, sites.el, h("div", { class: "pair compare-pair" }, overlay.el, distance.el), stats, message);
    overlay.onChange(() => show());
    let fuView = figFu;

    function setRange() {
      const v = VIEWS[axis.value];
      slider.disabled = v.along === null;
      if (v.along === null) return;
      const n = refGrid.shape[v.along];
      slider.max = String(n - 1);
      // En face: at the reference's surface, not mid-depth (speckle); B-scans: the middle.
      slider.value = String(v.along === 2 ? surfaceIndex(reference, refGrid) : Math.floor(n / 2));
    }

    async function show() {
      await showSlices();
      if (followup) overlay.show(followup, axis.value, Number(figRef.img.dataset.index ?? 0));
    }

    async function showSlices() {
      const v = VIEWS[axis.value];
      sites.setView(axis.value);
      const depth = v.depth ? refGrid.fov_mm[2] : null;
      figRef.setDepth(depth);
      fuView?.setDepth(depth);
      if (v.along === null) {
        where.textContent = "the brightest sample of each A-scan: the surface seen from above";
        figRef.show(axis.value, 0);
        if (fuView && followup) fuView.show(axis.value, 0);
        return;
      }
      const i = Number(slider.value);
      const pos = (i + 0.5) * pitchMm(refGrid, v.along); // the slice's centre, mm
      where.textContent = `${v.name} = ${num(pos, 3)} mm (slice ${i + 1} of ${refGrid.shape[v.along]})`;
      figRef.show(axis.value, i);
      if (fuView && followup) {
        const g = await gridOf(followup);
        // The same physical position in the follow-up's grid (the same index on one grid).
        const j = Math.min(g.shape[v.along] - 1, Math.max(0, Math.floor(pos / pitchMm(g, v.along))));
        fuView.show(axis.value, j);
      }
    }

    async function showStats() {
      if (!followup) return;
      try {
        const c = await get(`biopsies/${followup.id}/comparison`, { signal });
        overlay.setPose(c);
        distance.show(followup, c);
        const e = c.residual_error;
        fill(stats, h("h3", {}, `What changed: follow-up ${followup.id} against reference ${reference.id}`),
          facts([
            // Each figure says what it is of: the follow-up's own C-scan (taken after the job's
            // last iteration, so not the job's "last |t|"), and which statistic.
            ["Residual error of the follow-up scan (reference − follow-up pose, estimates)",
              `t = (${e.slice(0, 3).map((x) => num(1000 * x, 1)).join(", ")}) µm, θu = (${e.slice(3).map((x) => num(x, 3)).join(", ")})°`],
            ["Residual norms of the follow-up scan |t|, |θu|", `${micrometres(c.residual_translation_mm)}, ${degrees(c.residual_rotation_deg)}`],
            ["Distance of each follow-up surface point to the nearest reference point (where the scanner saw both, no re-alignment)",
              `mean ${micrometres(c.distances.mean_mm)} · median ` +
              `${micrometres(c.distances.median_mm)} · 95th percentile ${micrometres(c.distances.p95_mm)} · max ${micrometres(c.distances.max_mm)}`],
            ["Unchanged: that distance within 20 µm", `${num(100 * c.distances.within_20um_fraction, 1)} % of the follow-up's ${followup.n_points} surface points`],
          ]));
      } catch (exc) {
        if (exc.name !== "AbortError") fill(stats, h("p", { class: "error" }, exc.message));
      }
    }

    axis.addEventListener("change", () => { setRange(); show(); });
    slider.addEventListener("input", () => {
      clearTimeout(timer);
      timer = setTimeout(show, DEBOUNCE_MS);
    });
    pick.addEventListener("change", async () => {
      followup = followups.find((b) => String(b.id) === pick.value) ?? null;
      if (!followup) return;
      title();
      const next = figure("Follow-up", followup, await gridOf(followup));
      pair.replaceChild(next.el, pair.lastChild);
      fuView = next;
      show();
      showStats();
    });
    setRange();
    show();
    showStats();
  }

  return () => {
    abort.abort();
    clearTimeout(timer);
    container.replaceChildren();
  };
}

/**
 * A horizontal scale bar: `cls` (its gradient, in the style sheet), ticks [[fraction, text]],
 * a title under it.
 */
function scaleBar(cls, ticks, title, dataset = {}) {
  return h("div", { class: `scale ${cls}`, dataset },
    h("div", { class: "scale-ramp" }),
    h("div", { class: "scale-ticks" }, ticks.map(([at, text]) => {
      const tick = h("span", { class: "tick" }, text);
      tick.style.left = `${100 * at}%`; // CSSOM, which the page's CSP allows
      return tick;
    })),
    h("p", { class: "scale-title muted small" }, title));
}

/** The grey level's dB scale of a biopsy's counts (its grid's `intensity`), or why none. */
function intensityScale(intensity) {
  if (!intensity) {
    return h("p", { class: "muted small intensity-note", dataset: { db: "none" } },
      "Grey level: log-scaled OCT intensity (black: weakest, white: brightest); this scanner " +
      "recorded no dB scale, so none is given. The bar at the bottom right is to scale.");
  }
  const [lo, hi] = intensity.db_window;
  const ticks = [];
  for (let db = Math.ceil(lo / 10) * 10; db <= hi + 1e-9; db += 10) {
    ticks.push([(db - lo) / (hi - lo), `${num(db, 0)}`]);
  }
  const floor = intensity.noise_floor_db;
  return scaleBar("scale-db", ticks,
    `Grey level: OCT intensity in dB (log-compressed, ${num(intensity.db_per_count, 3)} dB per ` +
    `grey level; black ${num(lo, 0)} dB, white ${num(hi, 0)} dB). 0 dB: ${intensity.zero_db}` +
    (floor !== null && floor !== undefined ? `; this scan's noise floor at ${num(floor, 1)} dB.` : ".") +
    " The bar at the bottom right of the image is to scale.",
    { db: `${lo},${hi}` });
}

/** A depth axis in mm beside a B-scan (depth runs down the image); `set(null)` hides it. */
function depthScale() {
  const el = h("div", { class: "depth-axis", hidden: true, "aria-label": "depth axis" });
  return {
    el,
    set(depthMm) {
      el.hidden = !depthMm;
      if (!depthMm || el.dataset.depth === String(depthMm)) return;
      el.dataset.depth = String(depthMm);
      const step = depthMm > 2.5 ? 0.5 : 0.25;
      const ticks = [];
      for (let z = 0; z <= depthMm + 1e-9; z += step) ticks.push(z);
      fill(el, h("span", { class: "depth-title" }, "depth (mm)"),
        ticks.map((z) => {
          const tick = h("span", { class: "tick" }, num(z, 2));
          tick.style.top = `${(100 * z) / depthMm}%`; // CSSOM, which the page's CSP allows
          return tick;
        }));
    },
  };
}

/** One biopsy's slice, with who took it and when, and its grey level's dB scale. */
function figure(role, b, grid) {
  const depth = depthScale();
  const img = h("img", { class: "slice-img", alt: `${role} biopsy ${b.id}: slice`,
    dataset: { biopsy: String(b.id), role: role.toLowerCase() } });
  const status = h("p", { class: "muted small" });
  img.addEventListener("load", () => { status.textContent = ""; img.dataset.loaded = img.dataset.src; });
  img.addEventListener("error", () => { status.textContent = "This slice could not be rendered."; });
  const el = h("figure", { class: "slice" },
    h("figcaption", {}, h("strong", {}, `${role} ${b.id}`),
      ` · ${when(b.acquired_at)} · by ${b.acquired_by}`,
      h("span", { class: "muted small block" }, qualityWords(b))),
    h("div", { class: "slice-frame" }, img, depth.el), status, intensityScale(grid.intensity));
  return {
    el,
    img,
    /** A depth axis in mm beside a B-scan (depth runs down the image), none en face. */
    setDepth(depthMm) {
      depth.set(depthMm);
    },
    show(axis, index) {
      const src = `/api/v1/biopsies/${b.id}/slices?axis=${axis}&index=${index}`;
      if (img.dataset.src === src) return;
      img.dataset.src = src;
      img.dataset.axis = axis;
      img.dataset.index = String(index);
      img.src = src;
    },
  };
}

const COMPARE_VIEWS = {
  overlay: "Overlay: reference magenta, follow-up green",
  difference: "Difference: follow-up − reference",
  followup: "The follow-up alone, on the reference's pixels",
};

/**
 * The follow-up laid on the reference (the server resamples it through the residual pose,
 * the final estimate's error, so that each pixel is the same tissue in both), the same slice
 * as the reference's: overlay, difference or the aligned follow-up, with its legend and the
 * pose it was aligned by.
 */
function compareFigure(refGrid) {
  const mode = h("select", { name: "compare" },
    Object.entries(COMPARE_VIEWS).map(([value, label]) => h("option", { value }, label)));
  const img = h("img", { class: "slice-img compare-img",
    alt: "the follow-up laid on the reference by the residual pose" });
  const pose = h("p", { class: "small alignment" }, "Reading the residual pose…");
  const legend = h("div", { class: "compare-legend" });
  const depth = depthScale(); // on the reference's pixels: the reference's depth
  const el = h("figure", { class: "slice overlay-fig", hidden: true },
    h("figcaption", {}, h("strong", {}, "Follow-up on the reference"), " · aligned by the residual pose"),
    field("Compare", mode), h("div", { class: "slice-frame" }, img, depth.el), legend, pose);
  img.addEventListener("load", () => { el.dataset.composed = img.dataset.src; });
  const unit = refGrid.intensity ? "dB" : "grey levels";
  const span = refGrid.intensity ? 20 : 64; // the server's DIFFERENCE_RANGE_DB / _COUNTS
  function setLegend() {
    if (mode.value === "difference") {
      fill(legend, scaleBar("scale-diff", [[0, `−${span}`], [0.25, `−${span / 2}`], [0.5, "0"],
        [0.75, `+${span / 2}`], [1, `+${span}`]],
      `Follow-up − reference (${unit}; both smoothed over ~3 voxels to damp speckle): green ` +
        "brighter in the follow-up, magenta brighter in the reference, black where they agree."));
    } else if (mode.value === "overlay") {
      fill(legend, h("ul", { class: "legend" },
        h("li", {}, h("span", { class: "swatch swatch-ref-magenta" }), "reference only"),
        h("li", {}, h("span", { class: "swatch swatch-fu-green" }), "follow-up only"),
        h("li", {}, h("span", { class: "swatch swatch-both" }), "both (grey: they agree)")));
    } else {
      fill(legend, refGrid.intensity ? intensityScale(refGrid.intensity) : null);
    }
    el.dataset.view = mode.value;
  }
  setLegend();
  let changed = () => {};
  mode.addEventListener("change", () => { setLegend(); changed(); });
  return {
    el,
    onChange(fn) { changed = fn; },
    /** The residual pose the server aligned by, in words (from …/comparison). */
    setPose(c) {
      const e = c.residual_error;
      fill(pose, h("strong", {}, "Aligned by the residual pose "),
        "(the final estimate's error, reference − follow-up): ",
        `t = (${e.slice(0, 3).map((x) => num(1000 * x, 1)).join(", ")}) µm, ` +
        `θu = (${e.slice(3).map((x) => num(x, 3)).join(", ")})°; |t| ${micrometres(c.residual_translation_mm)}, ` +
        `|θu| ${degrees(c.residual_rotation_deg)}. The follow-up is resampled through it onto the ` +
        "reference's pixels, so that what differs is the tissue, not the pose.");
      pose.dataset.pose = e.join(",");
    },
    show(followup, axis, index) {
      const src = `/api/v1/biopsies/${followup.id}/comparison/slices?axis=${axis}` +
        `${axis === "surface" ? "" : `&index=${index}`}&view=${mode.value}`;
      el.hidden = false;
      depth.set(VIEWS[axis]?.depth ? refGrid.fov_mm[2] : null);
      if (img.dataset.src === src) return;
      img.dataset.src = src;
      img.src = src;
    },
  };
}

/** Did the 95th percentile set the colour scale (else the API's floor did)? */
const scaleByP95 = (c) => Math.abs(c.colour_scale_mm - c.distances.p95_mm) <= 1e-9;

/** Which rule gave the colour scale's top (the API's: the 95th percentile, at least a floor). */
export function scaleRule(c) {
  const p95 = micrometres(c.distances.p95_mm);
  return scaleByP95(c)
    ? `Yellow starts at the 95th percentile of the distances (${p95}).`
    : `Yellow starts at the scale's floor, ${micrometres(c.colour_scale_mm)}: the 95th ` +
      `percentile of the distances (${p95}) is below it, so small distances stay dark.`;
}

/** The follow-up from above, coloured by its distance to the reference, with its legend. */
function distanceFigure() {
  const img = h("img", { class: "slice-img distance-img",
    alt: "the follow-up's surface coloured by its distance to the reference" });
  const legend = h("div", { class: "distance-legend" });
  const el = h("figure", { class: "slice distance-fig", hidden: true },
    h("figcaption", {}, h("strong", {}, "What moved"), " · the follow-up's surface from above, " +
      "each point coloured by its distance to the reference"), img, legend);
  img.addEventListener("load", () => { el.dataset.loaded = img.dataset.src; });
  return {
    el,
    show(followup, c) {
      const top = 1000 * c.colour_scale_mm; // µm
      const ticks = [0, 0.25, 0.5, 0.75, 1].map((f) => [f, num(f * top, top < 40 ? 1 : 0)]);
      fill(legend, scaleBar("scale-viridis", ticks,
        `Distance to the reference (µm): purple 0 µm (unchanged), through blue and green, to ` +
        `yellow ${num(top, 1)} µm or more. ${scaleRule(c)} The same colours as the 3D view and ` +
        "the PLY. Grey: the surface where no point was kept.",
        { scaleUm: String(top), rule: scaleByP95(c) ? "p95" : "floor" }));
      const src = `/api/v1/biopsies/${followup.id}/comparison/map`;
      el.hidden = false;
      if (img.dataset.src !== src) {
        img.dataset.src = src;
        img.src = src;
      }
    },
  };
}
