// Step 3's large status: in plain words how far the sample is from its reference ("0.8 mm
// and 3° from its reference — moving", "Back at its reference, within its tolerance (5.0 µm and
// 0.050°): the last scan reads 1.3 µm and 0.012°"),
// whose sample it is, a progress bar on rig time with an estimate of the time left, and why
// rig time may run ahead of the wall clock in simulation. The engineering (criterion,
// gains, TABLE II) stays in the job's Advanced disclosure below.

import { fill, h } from "./dom.js";
import { angle, distance, duration, LIVE, sentence } from "./format.js";

const norms = (e) => [Math.hypot(...e.slice(0, 3)), Math.hypot(...e.slice(3, 6))];
/** Tolerances when a job's params leave them to the server (the fast strategy's). */
const FALLBACK_TOL = [0.005, 0.05];
const KNOWN_ENDS = new Set(["converged", "settled", "failed", "stopped", "interrupted"]);
const EMERGENCY = /emergency stop/i;
/** What a person does after an orderly stop (an emergency stop has its remedy instead). */
const GO_ON = "To go on, press Reposition again: a new job starts from where the robot is now.";

/** The error a job ended with: its named fields where the API gives them, else the vector. */
function finalNorms(job, rows) {
  const n = job?.error_named;
  if (n && Number.isFinite(n.t_norm_um) && Number.isFinite(n.rotation_deg)) {
    return [n.t_norm_um / 1000, n.rotation_deg];
  }
  const e = job?.error ?? rows[rows.length - 1]?.error;
  return e ? norms(e) : null;
}

/**
 * Rig seconds left, roughly: the error's recent rate of decrease (per iteration, of its
 * larger share of the tolerance), the iterations that leaves until within the tolerance,
 * plus the scans that confirm it, at the recent rig time per iteration. null while that
 * cannot be told (too few scans, an error not decreasing).
 */
export function rigSecondsLeft(rows, params) {
  const timed = rows.filter((r) => Number.isFinite(r.rig_time_s) && r.error);
  if (timed.length < 3) return null;
  const tol = [params?.tol_t_mm ?? FALLBACK_TOL[0], params?.tol_r_deg ?? FALLBACK_TOL[1]];
  const share = (r) => Math.max(...norms(r.error).map((v, i) => v / tol[i]));
  const last = timed[timed.length - 1];
  const k = Math.min(4, timed.length - 1);
  const before = timed[timed.length - 1 - k];
  const perIteration = (last.rig_time_s - before.rig_time_s) / k;
  const confirm = params?.strategy === "fast" ? 2 : params?.k_converged ?? 1;
  const now = share(last);
  if (now <= 1) return confirm * perIteration;
  const rate = (now / share(before)) ** (1 / k);
  if (!(rate < 0.97) || !(perIteration > 0)) return null;
  const needed = Math.ceil(Math.log(now) / -Math.log(rate));
  return (needed + confirm) * perIteration;
}

export class StatusPanel {
  constructor(parent, app) {
    this.app = app;
    this.headline = h("p", { class: "big-status", dataset: { state: "idle" }, role: "status" },
      "No repositioning yet.");
    this.who = h("p", { class: "status-who" });
    this.reason = h("p", { class: "status-reason" });
    this.bar = h("progress", { class: "rig-progress", max: "1", value: "0",
      "aria-label": "rig time" });
    this.time = h("p", { class: "status-time" });
    this.warnings = h("ul", { class: "status-warnings" });
    this.links = h("p", { class: "status-links" });
    this.note = h("p", { class: "muted small rig-time-note" });
    this.root = h("div", { class: "status-panel" }, this.headline, this.who, this.reason,
      this.bar, this.time, this.warnings, this.links, this.note);
    this.bar.hidden = true;
    parent.append(this.root);
  }

  /** Nothing running, with what to do next. */
  idle(text) {
    this.setHeadline("idle", text);
    for (const el of [this.who, this.reason, this.time, this.links, this.warnings]) fill(el);
    this.bar.hidden = true;
    fill(this.note);
  }

  starting(text) {
    this.idle(text);
    this.setHeadline("starting", text);
  }

  setHeadline(state, text) {
    this.headline.dataset.state = state;
    fill(this.headline, text);
  }

  /** The job as it is now: its row, its rows so far, whose sample it is. */
  update({ job, rows, names }) {
    if (!job) return;
    const live = LIVE.has(job.state);
    const last = rows[rows.length - 1];
    const now = live ? (last ? norms(last.error) : null) : finalNorms(job, rows);
    const far = now ? `${distance(now[0])} and ${angle(now[1])}` : null;
    let words;
    let state = job.state;
    if (live) words = far ? `${far} from its reference — moving` : "Starting: taking the first scan…";
    // A verdict rests on the series and its bound, not on one scan: the headline says the
    // tolerance it met and, apart, what the last scan read (a new user took "within" for a bound).
    else if (job.state === "converged") {
      const tol = [job.params?.tol_t_mm ?? FALLBACK_TOL[0], job.params?.tol_r_deg ?? FALLBACK_TOL[1]];
      const met = `within its tolerance (${distance(tol[0])} and ${angle(tol[1])})`;
      words = far ? `Back at its reference, ${met}: the last scan reads ${far}` : `Back at its reference, ${met}`;
    }
    else if (job.state === "settled") words = `Settled near its reference${far ? `: ${far} from it` : ""}`;
    else if (KNOWN_ENDS.has(job.state)) {
      words = `Not back at its reference${far ? `: ${far} from it` : ""} — ${job.state}`;
    } else {
      state = "other"; // a state this console does not know: said neutrally, as the API words it
      words = `${sentence(job.state).replace(/\.$/, "")}${far ? `: ${far} from its reference` : ""}`;
    }
    this.setHeadline(state, words);
    this.headline.dataset.jobState = job.state;
    fill(this.who, names ? `${names}` : `Reference biopsy ${job.biopsy_id}`, ` · repositioning ${job.id}`);
    // Why it ended, where a person acts on it (a failure, a stop, a settled job's bound);
    // a convergence's reason is its criterion: in the job's Advanced part.
    fill(this.reason, !live && job.reason && job.state !== "converged" ? sentence(job.reason) : "",
      !live && job.state === "stopped" && !EMERGENCY.test(job.reason ?? "") ? " " + GO_ON : "");
    this.renderTime(job, rows, live);
    fill(this.warnings, (job.warnings ?? []).map((w) => h("li", { class: "warn-line" }, sentence(w))));
    const failed = ["failed", "interrupted"].includes(job.state) || (job.state === "stopped" &&
      EMERGENCY.test(job.reason ?? ""));
    fill(this.links, !live && job.followup_biopsy_id ? h("a", { href: `#/biopsies/${job.followup_biopsy_id}`,
      class: "open-followup primary-link" }, "Compare the follow-up with its reference →") : null,
    // What to do about a failure is the job's remedy, below with its buttons: one click away.
    failed && this.onRemedy ? h("button", { type: "button", class: "to-remedy",
      onclick: () => this.onRemedy() }, "What to do ↓") : null);
  }

  renderTime(job, rows, live) {
    const times = rows.map((r) => r.rig_time_s).filter(Number.isFinite);
    const spent = times.length ? times[times.length - 1] : job.rig_time_s;
    const sim = Boolean(this.app.devices?.scanner.simulated || this.app.devices?.hexapod.simulated);
    fill(this.note, sim ? "Rig time is what the scans and moves take on the rig (each C-scan at " +
      "the scanner's line rate, each move with its settling). The simulator computes them " +
      "without waiting them out, so rig time can run ahead of the clock on the wall, or " +
      "behind it when this computer is busy." : "");
    if (!Number.isFinite(spent)) {
      this.bar.hidden = !live;
      this.bar.removeAttribute("value"); // indeterminate: no rig time yet
      fill(this.time, live ? "Rig time: waiting for the first scan." : "");
      return;
    }
    this.bar.hidden = false;
    if (!live) {
      this.bar.max = 1;
      this.bar.value = 1;
      fill(this.time, `Took ${duration(spent)} of rig time.`);
      this.time.dataset.left = "0";
      return;
    }
    const left = rigSecondsLeft(rows, job.params);
    if (left === null) {
      this.bar.removeAttribute("value");
      fill(this.time, `Rig time ${duration(spent)} · time left: estimating…`);
      delete this.time.dataset.left;
    } else {
      this.bar.max = spent + left;
      this.bar.value = spent;
      fill(this.time, `Rig time ${duration(spent)} · about ${duration(left)} left`);
      this.time.dataset.left = String(left);
    }
  }
}
