// One servo job: its state in words, the error per DoF versus iteration (Fig. 8), the
// velocities (Fig. 9), the centroid's 3D path (Fig. 7) and the final errors in the form of
// TABLE II. Live from the job's event stream while it runs, from its stored trace after.

import { followEvents, get, post } from "./api.js";
import { COLORS, LineChart, PathChart } from "./charts.js";
import { h, fill } from "./dom.js";
import { allows, criterionWords, degrees, meanStdAbs, micrometres, num, sentence, stateWords,
  TERMINAL, when } from "./format.js";
import { namesOf, namesWords } from "./names.js";
import { replaceBox, tiltBox } from "./replace.js";
import { remedyBox } from "./remedy.js";
import { retriesFor } from "./retry.js";

const AXES = ["x", "y", "z"];
// One unit per quantity on this screen: errors in µm, positions in mm, angles in °.
const errorUnit = () => ["µm", 1000];
const speedUnit = () => ["mm/s", 1];
const norms = (e) => [Math.hypot(...e.slice(0, 3)), Math.hypot(...e.slice(3, 6))];

function gainWords(name, g) {
  if (typeof g === "number") return `${name} = ${g}`;
  if (g && typeof g === "object") {
    return `${name} adaptive (λ0 ${g.lambda_0}, λ∞ ${g.lambda_inf}, λ'0 ${g.lambda_dot_0})`;
  }
  return `${name} –`;
}

export class JobView {
  /**
   * @param parent where the view goes
   * @param app the console (its session: Stop needs lims; its devices for the remedies)
   * @param onEnd called with the job once it has ended (and the follow-up is stored)
   * @param onRetry called with (biopsy id, request body) to try a failed job again
   */
  constructor(parent, { app, onEnd = () => {}, onRetry = null, readOnly = false, status = null,
    advancedOpen = false }) {
    this.app = app;
    this.session = app.session;
    this.onRetry = onRetry;
    this.onEnd = onEnd;
    this.readOnly = readOnly;
    this.status = status; // step 3's large status, told of every change (or none)
    this.advancedOpen = advancedOpen;
    this.names = null; // "Patient PAT-1 · sample “wing”", once read
    this.abort = new AbortController();
    this.job = null;
    this.rows = [];
    this.reference = null;
    this.root = h("section", { class: "panel job", "aria-live": "polite" });
    parent.append(this.root);
    this.build();
  }

  build() {
    this.title = h("h2", {}, "Servo job");
    this.stateEl = h("p", { class: "state", dataset: { state: "" } }, "–");
    this.criterion = h("p", { class: "criterion" });
    this.remedy = h("div", { class: "job-remedy" });
    this.progress = h("p", { class: "progress muted" });
    this.stopButton = h("button", { class: "danger", onclick: () => this.stop(),
      disabled: true }, "Stop this job");
    this.links = h("span", { class: "links" });
    this.message = h("p", { class: "error", role: "alert" });
    this.stream = h("div", { class: "stream-state", role: "status" });
    // The engineering (the criterion, the loop's iterations and compute time, TABLE II) is
    // behind one disclosure: a pathologist reads the state and the large status above.
    this.advanced = h("details", { class: "advanced job-advanced", open: this.advancedOpen },
      h("summary", {}, "Advanced: the criterion, the iterations and the errors in the form of TABLE II"),
      this.criterion, this.progress);
    const head = h("div", { class: "job-head" }, this.title, this.stateEl, this.advanced,
      this.remedy, this.stream,
      h("div", { class: "row" }, this.readOnly ? null : this.stopButton, this.links),
      this.message);
    const fig8 = h("div", { class: "grid-2" });
    const fig9 = h("div", { class: "grid-2" });
    const fig7 = h("div");
    this.tables = h("figure", { class: "fig table2" }, h("figcaption", {},
      "Poses and errors in the form of the paper's TABLE II"),
    this.poseTable = h("table", { class: "table2 poses" }),
    this.table = h("table", { class: "table2 errors" }));
    this.advanced.append(this.tables);
    this.root.append(head,
      h("figure", { class: "fig fig8" }, this.fig8Caption = h("figcaption", {}), fig8),
      h("figure", { class: "fig fig9" }, h("figcaption", {},
        "Scanner-frame velocities v and ω (Fig. 9)"), fig9),
      h("figure", { class: "fig fig7" }, h("figcaption", {},
        "Path of the sample's centroid (Fig. 7)"), fig7));
    // Rows tx|θux, ty|θuy, tz|θuz: translations left, rotations right, as the paper's Fig. 8.
    this.errorCharts = [0, 3, 1, 4, 2, 5].map((k) => {
      const t = k < 3;
      const name = t ? `t${AXES[k]}` : `θu${AXES[k - 3]}`;
      const chart = new LineChart(fig8, {
        title: `e ${name}`,
        series: [{ label: name, color: COLORS[k % 3] }],
        unit: t ? errorUnit : "°",
        height: 130,
      });
      chart.canvas.dataset.dof = name;
      return [k, chart];
    });
    this.velocity = new LineChart(fig9, { title: "v", unit: speedUnit,
      series: AXES.map((a, i) => ({ label: `v${a}`, color: COLORS[i] })) });
    this.angular = new LineChart(fig9, { title: "ω", unit: "°/s",
      series: AXES.map((a, i) => ({ label: `ω${a}`, color: COLORS[i] })) });
    this.path = new PathChart(fig7, { title: "centroid" });
    this.charts = [...this.errorCharts.map(([, c]) => c), this.velocity, this.angular, this.path];
  }

  /** Show a job (its row from the API) and follow it to its end. */
  async show(job) {
    this.job = job;
    this.rows = [];
    this.charts.forEach((c) => c.clear());
    this.title.textContent = `Repositioning ${job.id}`;
    this.root.dataset.jobId = String(job.id);
    const bands = [job.params.tol_t_mm, job.params.tol_r_deg];
    this.errorCharts.forEach(([k, c]) => { c.band = bands[k < 3 ? 0 : 1] ?? null; });
    this.fig8Caption.textContent = "Error e = reference − current for each DoF versus " +
      `iteration (the paper's Fig. 8)${bands[0] ? "; the green band is the tolerance" : ""}`;
    this.setState(job.state, job.reason);
    this.renderTable();
    this.renderCriterion();
    this.tell();
    try {
      this.reference = await get(`biopsies/${job.biopsy_id}`, { signal: this.abort.signal });
      await this.readNames(job);
      const T = this.reference.T_oct_sample;
      this.path.setTarget([T[0][3], T[1][3], T[2][3]]);
      if (TERMINAL.has(job.state)) {
        const trace = await get(`jobs/${job.id}/trace`, { signal: this.abort.signal });
        trace.rows.forEach((r) => this.addRow(r));
        await this.finish();
      } else {
        await this.follow();
      }
    } catch (exc) {
      if (exc.name !== "AbortError") this.message.textContent = exc.message;
    }
  }

  /** Step 3's status, told of the job as it is now. */
  tell() {
    this.status?.update({ job: this.job, rows: this.rows, names: this.names });
  }

  /** Whose sample this is: the patient's LIMS id and the sample's label (the Job carries
   * their ids; the reference biopsy its sample where an older server's Job does not). */
  async readNames(job) {
    if (!this.app.allows("lims")) return; // a viewer reads no patient records: the id stays
    try {
      const { patient, sample } = await namesOf(job, { signal: this.abort.signal });
      this.names = namesWords({ patient, sample });
      this.title.textContent = `${patient.external_id} · ${sample.label} — repositioning ${job.id}`;
      this.root.dataset.patient = patient.external_id;
      this.tell();
    } catch (exc) {
      if (exc.name === "AbortError") throw exc; // else the id stays the title
    }
  }

  /** Follow the live stream; say when it dropped, and offer to reconnect once it gave up. */
  async follow() {
    const job = this.job;
    fill(this.stream);
    try {
      await followEvents(`jobs/${job.id}/events`, {
        signal: this.abort.signal,
        isDone: () => TERMINAL.has(this.job.state),
        onEvent: (ev) => this.onEvent(ev),
        onOpen: () => {
          if (this.stream.dataset.stream === "dropped") {
            this.stream.dataset.stream = "resumed";
            fill(this.stream, h("p", { class: "muted small" }, "Live updates resumed."));
          }
        },
        onDrop: (attempt, retries) => {
          this.stream.dataset.stream = "dropped";
          fill(this.stream, h("p", { class: "warn-line" }, h("strong", {}, "Live updates lost: "),
            `the job's event stream dropped; reconnecting (try ${attempt} of ${retries})… The job ` +
            "itself goes on on the server; its plots resume where they stopped."));
        },
      });
    } catch (exc) {
      if (exc.name === "AbortError") return;
      this.stream.dataset.stream = "lost";
      fill(this.stream, remedyBox(this.app, {
        text: `live updates stopped: ${exc.message}`,
        heading: "Not connected",
        retry: { label: "Reconnect", run: () => this.reconnect() },
      }));
    }
  }

  /** After a lost stream: read the job again, then its trace or its stream. */
  async reconnect() {
    fill(this.stream, h("p", { class: "muted small" }, "Reconnecting…"));
    try {
      const job = await get(`jobs/${this.job.id}`, { signal: this.abort.signal });
      await this.show(job);
    } catch (exc) {
      if (exc.name !== "AbortError") {
        fill(this.stream, remedyBox(this.app, { text: `live updates stopped: ${exc.message}`,
          heading: "Not connected", retry: { label: "Reconnect", run: () => this.reconnect() } }));
      }
    }
  }

  onEvent(ev) {
    if (ev.event === "iteration") this.addRow(ev.data);
    else if (ev.event === "state") {
      this.job = { ...this.job, state: ev.data.state, reason: ev.data.reason };
      this.setState(ev.data.state, ev.data.reason);
      if (TERMINAL.has(ev.data.state)) this.finish();
    } else if (ev.event === "error") this.message.textContent = ev.data.detail;
  }

  addRow(r) {
    this.rows.push(r);
    this.errorCharts.forEach(([k, c]) => c.push(r.iteration, [r.error[k]]));
    this.velocity.push(r.iteration, r.v_c.slice(0, 3));
    this.angular.push(r.iteration, r.v_c.slice(3, 6));
    const T = r.T_oct_sample;
    if (T.every((row) => row.every(Number.isFinite))) this.path.push([T[0][3], T[1][3], T[2][3]]);
    // The iteration as the charts' x axis and the trace number it (the API's, from 0); the
    // time a person waits is the rig's (scans, moves), the loop's compute only in brackets.
    const rig = Number.isFinite(r.rig_time_s) ? `rig time ${num(r.rig_time_s, 1)} s ` +
      `(compute ${num(r.time_s, 1)} s)` : `compute time ${num(r.time_s, 1)} s (rig time not recorded)`;
    this.progress.textContent = `iteration ${r.iteration} · ${rig} since the start · ` +
      `this iteration's C-scan: ${r.n_points} surface points` +
      (r.n_pca_points != null ? ` (${r.n_pca_points} of them for the PCA)` : "");
    this.progress.dataset.iteration = String(r.iteration);
    this.tell();
    this.root.dataset.iterations = String(this.rows.length);
    if (!this.tablePending) { // the table follows the run, once per frame at most
      this.tablePending = true;
      requestAnimationFrame(() => {
        this.tablePending = false;
        this.renderTable();
        this.renderCriterion();
      });
    }
  }

  setState(state, reason) {
    // A convergence's reason is its criterion in the loop's words: in the Advanced part
    // (renderCriterion); a failure's or a stop's reason is what a person acts on: shown.
    this.stateEl.textContent = state === "converged" ? "Converged: back at the reference, within the tolerance"
      : stateWords(state, reason);
    this.stateEl.dataset.state = state;
    this.root.dataset.state = state;
    this.tell();
    const live = !TERMINAL.has(state);
    this.stopButton.disabled = !live || !allows(this.session.role, "lims");
    this.stopButton.title = allows(this.session.role, "lims") ? "" : "needs the lims role";
  }

  async finish() {
    try {
      this.job = await get(`jobs/${this.job.id}`, { signal: this.abort.signal });
    } catch (exc) {
      if (exc.name === "AbortError") return;
    }
    this.setState(this.job.state, this.job.reason);
    this.renderTable();
    this.renderCriterion();
    this.renderRemedy();
    const job = this.job;
    fill(this.links,
      h("a", { href: `#/jobs/${job.id}` }, "job page"), " · ",
      h("a", { href: `/api/v1/jobs/${job.id}/trace.csv`, download: "" }, "trace (CSV)"),
      job.followup_biopsy_id ? [" · ", h("a", { href: `#/biopsies/${job.followup_biopsy_id}`,
        class: "open-followup" }, "compare the follow-up with its reference")] : null);
    this.onEnd(job);
  }

  async stop() {
    this.stopButton.disabled = true;
    this.message.textContent = "";
    try {
      const job = await post(`jobs/${this.job.id}/stop`);
      this.job = job;
      this.setState(job.state, job.reason);
    } catch (exc) {
      this.message.textContent = `Could not stop: ${exc.message}`;
      this.setState(this.job.state, this.job.reason);
    }
  }

  /** The verdict's criterion beside it, and the measured norms it was judged on. */
  renderCriterion() {
    const p = this.job?.params ?? {};
    // The fast strategy's verdict depends on its settings (scans in a row, windows, holds),
    // which the job's params leave to GET …/settings: read once, then worded with them.
    if (p.strategy === "fast" && this.job && this.fastFor !== this.job.id) {
      const id = (this.fastFor = this.job.id);
      this.fast = null;
      get(`jobs/${id}/settings`).then((s) => {
        if (this.fastFor !== id) return; // another job shown meanwhile
        this.fast = s.settings.fast;
        this.renderCriterion();
      }).catch(() => {}); // the defaults' words stay
    }
    const words = criterionWords({ ...p, fast: this.fast });
    const k = p.k_converged ?? 1;
    const last = this.rows.slice(-k).map((r) => norms(r.error));
    let measured = "";
    if (last.length) {
      const [t, r] = last[last.length - 1];
      // The loop's own last scan (not the follow-up biopsy's, which the viewer compares).
      measured = `the loop's last scan (iteration ${this.rows[this.rows.length - 1].iteration}): ` +
        `|t| = ${micrometres(t)}, |θu| = ${degrees(r)}`;
      if (p.strategy !== "fast" && p.convergence === "mean" && last.length > 1) {
        const mean = (i) => last.reduce((s, n) => s + n[i], 0) / last.length;
        measured += `; mean of the last ${last.length}: |t| = ${micrometres(mean(0))}, ` +
          `|θu| = ${degrees(mean(1))}`;
      }
    }
    const verdict = this.job?.state === "converged" && this.job.reason
      ? [h("strong", {}, "Verdict: "), sentence(this.job.reason), h("br")] : null;
    fill(this.criterion, verdict, words ? [h("strong", {}, "Criterion: "), `converged means ${words}`,
      p.method ? ` (method ${p.method}).` : ".", measured ? [h("br"), h("strong", {}, "Measured: "),
        measured, "."] : null] : "");
    this.criterion.dataset.criterion = p.convergence ?? "";
  }

  /** A failed or interrupted job: what happened, what to do, and the button for it. */
  renderRemedy() {
    const job = this.job;
    if (!job || !["failed", "interrupted", "stopped"].includes(job.state)) {
      fill(this.remedy);
      return;
    }
    const emergency = /emergency stop/i.test(job.reason ?? "");
    if (job.state === "stopped" && !emergency) { // stopped by a person on purpose
      fill(this.remedy);
      return;
    }
    const retries = this.onRetry && allows(this.session.role, "lims")
      ? retriesFor(job, this.onRetry) : {};
    if (job.remedy?.kind === "replace_sample") { // beyond the robot's reach: a hand's job
      fill(this.remedy, replaceBox(job.remedy));
      return;
    }
    if (job.remedy?.kind === "tilt_cover") { // a cover blanks the sample: a hand tilts it
      fill(this.remedy, tiltBox(job.remedy));
      return;
    }
    fill(this.remedy, remedyBox(this.app, { text: job.reason ?? stateWords(job.state),
      retries, params: job.params, repeat: false }));
  }

  renderTable() {
    const job = this.job;
    const first = this.rows[0]?.error;
    const final = job?.error ?? this.rows[this.rows.length - 1]?.error;
    const ref = this.reference?.pose;
    const done = TERMINAL.has(job?.state);
    // The paper: reference = initial pose + initial error, component by component. Every pose
    // here is the controller's estimate from the OCT (the true placement only the simulator
    // knows, and the robot's commanded axes are in the trace).
    const minus = (a, b) => (a && b ? a.map((v, i) => v - b[i]) : null);
    const poses = [
      ["reference pose (estimate)", ref],
      ["initial pose (estimate)", minus(ref, first)],
      ["reached pose (estimate)", done ? minus(ref, final) : null],
    ];
    fill(this.poseTable,
      h("caption", {}, "Poses of the sample's PCA frame (its principal axes) in the OCT frame, " +
        "as the controller estimates them from the C-scans: positions in mm, angles in °. The " +
        "simulator's “true placement” is of the sample model's own frame, a fixed offset from " +
        "its PCA frame: compare the two by their differences (the errors), not pose by pose."),
      h("thead", {}, h("tr", {}, h("th", {}, "pose"), AXES.map((a) => h("th", {}, `t${a} (mm)`)),
        AXES.map((a) => h("th", {}, `θu${a} (°)`)))),
      h("tbody", {}, poses.map(([name, v]) => h("tr", { dataset: { row: name.split(" (")[0] } },
        h("th", { scope: "row" }, name),
        [0, 1, 2].map((i) => h("td", {}, v ? num(v[i], 3) : "–")),
        [3, 4, 5].map((i) => h("td", {}, v ? num(v[i], 3) : "–"))))));
    const errors = [
      ["initial error", first],
      [done ? "final error" : "current error", final],
    ];
    const um = (v) => (v ? v.slice(0, 3).map((x) => x * 1000) : null);
    const head = h("tr", {}, h("th", {}, "error"),
      AXES.map((a) => h("th", {}, `t${a} (µm)`)), h("th", {}, "mean ± std of |tx|, |ty|, |tz| (µm)"),
      AXES.map((a) => h("th", {}, `θu${a} (°)`)), h("th", {}, "mean ± std of |θux|, |θuy|, |θuz| (°)"));
    const body = errors.map(([name, v]) => h("tr", { dataset: { row: name } },
      h("th", { scope: "row" }, name),
      [0, 1, 2].map((i) => h("td", {}, v ? num(um(v)[i], 1) : "–")),
      h("td", {}, v ? meanStdAbs(um(v)).map((x) => num(x, 1)).join(" ± ") : ""),
      [3, 4, 5].map((i) => h("td", {}, v ? num(v[i], 3) : "–")),
      h("td", {}, v ? meanStdAbs(v.slice(3)).map((x) => num(x, 3)).join(" ± ") : "")));
    const p = job?.params ?? {};
    const caption = h("caption", {}, job ? [
      "e = reference − current, from the loop's scans (initial: its first, final: its last; " +
        "the follow-up biopsy is a scan of its own). Mean ± std: of the three components' " +
        "absolute values, as the paper's TABLE II (not the norm |t|). ",
      `${p.method ?? ""} · ${gainWords("λt", p.lambda_t)}, ${gainWords("λr", p.lambda_r)} · `,
      p.tol_t_mm === null || p.tol_t_mm === undefined ? "the method's default tolerances · "
        : `tolerance ${micrometres(p.tol_t_mm)}, ${degrees(p.tol_r_deg)} · `,
      job.started_at ? `started ${when(job.started_at)} by ${job.created_by}`
        : `requested ${when(job.created_at)} by ${job.created_by}`] : "");
    fill(this.table, caption, h("thead", {}, head), h("tbody", {}, body));
  }

  dispose() {
    this.abort.abort();
    this.charts.forEach((c) => c.dispose());
    this.root.remove();
  }
}
