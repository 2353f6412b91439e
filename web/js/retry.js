// "Try again" after a failed job: the job's own request, as it was or changed the way its
// remedy says (lower gains, a larger tolerance), confirmed first with what changes.

import { confirmMove } from "./dialog.js";
import { degrees, micrometres, num } from "./format.js";

/** The fields of a job's params that a new RepositionRequest takes. */
const REQUEST_FIELDS = ["method", "lambda_t", "lambda_r", "control_step_s", "tol_t_mm", "tol_r_deg",
  "k_converged", "convergence", "k_diverging", "max_iterations", "min_points", "strategy"];
const MIN_GAIN = 1e-3; // the API's smallest gain (1/s)
/** The API's largest tolerances (mm, °). */
const MAX_TOL = [10, 45];

const peak = (g) => (typeof g === "number" ? g : g?.lambda_0);
const half = (x) => Math.max(x / 2, MIN_GAIN);
const halve = (g) => (typeof g === "number" ? half(g) : g && typeof g === "object"
  ? { lambda_0: half(g.lambda_0), lambda_inf: half(g.lambda_inf), lambda_dot_0: half(g.lambda_dot_0) }
  : g);
const short = (x) => String(Number(x.toPrecision(3)));
const gainText = (g) => (typeof g === "number" ? `${short(g)} 1/s`
  : `adaptive, λ0 ${short(g.lambda_0)} 1/s, λ∞ ${short(g.lambda_inf)} 1/s`);
const tolText = (t, r) => (t == null ? "the method's default" : `${micrometres(t)}, ${degrees(r)}`);

/** The request a job was started with (what its params keep of it). */
export function requestOf(params) {
  return Object.fromEntries(REQUEST_FIELDS.filter((f) => params[f] !== undefined &&
    params[f] !== null).map((f) => [f, params[f]]));
}

/** Each way of trying again: its button's label and the request it sends, with the lines
 * the confirmation shows of what it changes. */
export const VARIANTS = {
  same: { label: "Try again with the same settings", change: (body) => [body, []] },
  "lower-gains": {
    label: "Try again with lower gains (half λt and λr)",
    change: (body) => {
      // The control step stays the job's: a default one (1/max λ) would grow as the gains
      // shrink and keep λΔt, the overshoot, as it was.
      const dt = body.control_step_s ?? 1 / Math.max(peak(body.lambda_t), peak(body.lambda_r));
      const next = { ...body, lambda_t: halve(body.lambda_t), lambda_r: halve(body.lambda_r),
        control_step_s: dt };
      return [next, [
        ["λt", `${gainText(body.lambda_t)} → ${gainText(next.lambda_t)}`],
        ["λr", `${gainText(body.lambda_r)} → ${gainText(next.lambda_r)}`],
        ["Control step", `${num(dt, 3)} s, as before (so λΔt halves)`]]];
    },
  },
  "larger-tolerance": {
    label: "Try again with a larger tolerance (twice)",
    change: (body) => {
      if (body.tol_t_mm == null || body.tol_r_deg == null) return null;
      const next = { ...body, tol_t_mm: Math.min(2 * body.tol_t_mm, MAX_TOL[0]),
        tol_r_deg: Math.min(2 * body.tol_r_deg, MAX_TOL[1]) };
      return [next, [["Tolerance", `${tolText(body.tol_t_mm, body.tol_r_deg)} → ` +
        tolText(next.tol_t_mm, next.tol_r_deg)]]];
    },
  },
};

/**
 * The buttons' actions for a failed job: {variant: {label, run}}, each confirmed, then
 * ``onRetry(biopsy id, request body)``.
 */
export function retriesFor(job, onRetry) {
  const body = requestOf(job.params);
  const out = {};
  for (const [name, v] of Object.entries(VARIANTS)) {
    const changed = v.change(body);
    if (!changed) continue;
    const [next, changes] = changed;
    out[name] = {
      label: v.label,
      run: async () => {
        const go = await confirmMove({
          title: `Reposition to reference ${job.biopsy_id} again?`,
          lines: [`A new job with job ${job.id}'s settings${changes.length ? ", changed as below" : ""}: ` +
            "the robot moves the sample step by step toward the reference's pose. The emergency " +
            "stop (top right) halts it at any time."],
          pairs: [["Method", String(next.method ?? "–")],
            ...(changes.some(([k]) => k === "Tolerance") ? []
              : [["Tolerance", tolText(next.tol_t_mm, next.tol_r_deg)]]),
            ["Most iterations", String(next.max_iterations ?? "–")], ...changes],
          confirm: "Reposition again",
        });
        if (go) onRetry(job.biopsy_id, next);
      },
    };
  }
  return out;
}
