// Numbers with their units, times and job states in words.

const ROLE_ORDER = ["viewer", "lims", "operator", "admin"];

/** Does a token of role `have` include role `need`? (viewer < lims < operator < admin) */
export function allows(have, need) {
  return ROLE_ORDER.indexOf(have) >= ROLE_ORDER.indexOf(need);
}

export function num(x, digits = 3) {
  if (x === null || x === undefined || !Number.isFinite(x)) return "–";
  return x.toFixed(digits);
}

/** A server's phrase as a sentence: its first letter capitalised, one full stop at its end. */
export function sentence(text) {
  const s = String(text ?? "").trim();
  if (!s) return "";
  return s[0].toUpperCase() + s.slice(1) + (/[.!?]$/.test(s) ? "" : ".");
}

/** An error or a distance given in mm, always in µm (one unit for errors on every screen). */
export function micrometres(mm, digits = 1) {
  return Number.isFinite(mm) ? `${(mm * 1000).toFixed(digits)} µm` : "–";
}

/** A position given in mm, always in mm. */
export function millimetres(mm, digits = 3) {
  return Number.isFinite(mm) ? `${mm.toFixed(digits)} mm` : "–";
}

/** The convergence criterion a job was run with (its params), in words. */
export function criterionWords(p) {
  if (!p || !Number.isFinite(p.tol_t_mm) || !Number.isFinite(p.tol_r_deg)) return "";
  const k = p.k_converged ?? 1;
  const tol = `|t| ≤ ${micrometres(p.tol_t_mm)} and |θu| ≤ ${degrees(p.tol_r_deg)}`;
  if (p.strategy === "fast") {
    const n = p.fast?.n_verify ?? 2;
    if (p.fast?.hold_to_verify !== true) {
      const windows = p.fast?.regions === false ? "" : ", those before it on the full " +
        "pattern or on a window of it around the sample (where the scanner takes one)";
      const credit = p.fast?.step_credit === false ? "" : "; the first may be one beyond " +
        "it whose step leaves at most half of it at the rig's calibration bound";
      return `${n} consecutive scans at the reference's resolution with error norms within ` +
        `${tol}, the last a full scan of its pattern${windows}${credit} (coarse scans while ` +
        "far never count)";
    }
    const m = p.fast?.max_held ?? 3;
    return `the mean error of ${n}–${m} scans on the reference's full pattern, the platform ` +
      `held still between them, within ${tol} (coarse scans while far never count)`;
  }
  return p.convergence === "mean"
    ? `the mean of the last ${k} error norms within ${tol}, and the last one too`
    : `each of the last ${k} error norms within ${tol}`;
}

/** A length given in mm: in µm below 1 mm, else in mm. */
export function length(mm) {
  if (!Number.isFinite(mm)) return "–";
  return Math.abs(mm) < 1 ? `${(mm * 1000).toFixed(1)} µm` : `${mm.toFixed(3)} mm`;
}

export function degrees(deg, digits = 3) {
  return Number.isFinite(deg) ? `${deg.toFixed(digits)}°` : "–";
}

/** "2024-05-01 14:03:22" in the browser's time zone. */
export function when(iso) {
  if (!iso) return "–";
  const d = new Date(iso);
  const p = (v) => String(v).padStart(2, "0");
  return `${d.getFullYear()}-${p(d.getMonth() + 1)}-${p(d.getDate())} ` +
    `${p(d.getHours())}:${p(d.getMinutes())}:${p(d.getSeconds())}`;
}

/** The states a job is live in; every other state, one this console does not know too
 * (the server may add one), is an end: shown neutrally, never followed for ever. */
export const LIVE = new Set(["queued", "running"]);
export const TERMINAL = { has: (state) => typeof state === "string" && !LIVE.has(state) };

/** A job's state (and the reason it ended) as a sentence. */
export function stateWords(state, reason) {
  const tail = reason ? `: ${reason}` : "";
  switch (state) {
    case "queued": return "Queued: waiting to start";
    case "running": return "Running: repositioning the sample";
    case "converged": return `Converged${tail || ": within tolerance"}`;
    // As close as the method can measure, above the tolerance: the reason says within what.
    case "settled": return `Settled${tail || ": back within its 95 % bound, above the tolerance"}`;
    case "failed": return `Failed${tail}`;
    case "stopped": return `Stopped${tail}`;
    case "interrupted": return `Interrupted${tail || ": the server restarted while it ran"}`;
    default: return state ? `${sentence(state).replace(/\.$/, "")}${tail}` : "–";
  }
}

/** Mean ± std (population, as the paper's TABLE II) of |v_i|. */
export function meanStdAbs(values) {
  const a = values.map(Math.abs);
  const mean = a.reduce((s, v) => s + v, 0) / a.length;
  const std = Math.sqrt(a.reduce((s, v) => s + (v - mean) ** 2, 0) / a.length);
  return [mean, std];
}

/**
 * A biopsy's quality in words a pathologist reads: its one point count (the biopsy's
 * n_points: the stored cloud's), whether its shape gives a sure orientation, and warnings.
 */
export function qualityWords(b) {
  const q = b?.quality ?? {};
  const parts = [`${b?.n_points ?? "?"} surface points`];
  if (q.degenerate) parts.push("warning: its shape is too symmetric for a sure orientation");
  else if (Array.isArray(q.eigen_ratios)) parts.push("shape gives a clear orientation");
  if (q.icp_fitness !== null && q.icp_fitness !== undefined) {
    // ICP's fit statistic (after ICP aligned it, within ICP's match distance): not the
    // viewer's "unchanged within 20 µm", which compares the points where they were scanned.
    parts.push(`ICP fit to the reference: ${(100 * q.icp_fitness).toFixed(0)} % of its points ` +
      "matched once aligned" +
      (Number.isFinite(q.icp_rmse_mm) ? `, RMS ${micrometres(q.icp_rmse_mm)} over those` : ""));
  }
  if (q.touches_fov_border) parts.push("warning: touches the field of view's border");
  return parts.join(" · ");
}

/** An angle in °, with the digits its size needs (3° and 0.02°, not 3.000° and 0.020°). */
export function angle(deg) {
  if (!Number.isFinite(deg)) return "–";
  const a = Math.abs(deg);
  return `${a >= 10 ? a.toFixed(0) : a >= 1 ? a.toFixed(1) : a >= 0.1 ? a.toFixed(2) : a.toFixed(3)}°`;
}

/** A distance in mm in the unit a person reads: "0.8 mm", "12 µm", "1.3 µm". */
export function distance(mm) {
  if (!Number.isFinite(mm)) return "–";
  const a = Math.abs(mm);
  if (a >= 1) return `${a.toFixed(1)} mm`;
  if (a >= 0.1) return `${a.toFixed(2)} mm`;
  const um = a * 1000;
  return `${um >= 10 ? um.toFixed(0) : um.toFixed(1)} µm`;
}

/** A duration in s as "8 s", "1 min 20 s". */
export function duration(s) {
  if (!Number.isFinite(s)) return "–";
  const r = Math.max(0, Math.round(s));
  return r < 60 ? `${r} s` : `${Math.floor(r / 60)} min${r % 60 ? ` ${r % 60} s` : ""}`;
}
