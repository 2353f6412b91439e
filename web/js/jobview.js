// One servo job: its state in words, the error per DoF versus iteration (Fig. 8), the
// velocities (Fig. 9), the centroid's 3D path (Fig. 7) and the final errors in the form of
// TABLE II. Live from the job's event stream while it runs, from its stored trace after.

import { followEvents, get, post } from "./api.js";
import { COLORS, LineChart, PathChart } from "./charts.js";
import { h, fill } from "./dom.js";
import { allows, meanStdAbs, num, stateWords, TERMINAL, when } from "./format.js";

const AXES = ["x", "y", "z"];
const lengthUnit = (maxAbs) => (maxAbs < 1 ? ["µm", 1000] : ["mm", 1]);
const speedUnit = (maxAbs) => (maxAbs < 1 ? ["µm/s", 1000] : ["mm/s", 1]);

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
   * @param session {name, role} of the signed-in token (Stop needs lims)
   * @param onEnd called with the job once it has ended (and the follow-up is stored)
   */
  constructor(parent, { session, onEnd = () => {}, readOnly = false }) {
    this.session = session;
    this.onEnd = onEnd;
    this.readOnly = readOnly;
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
    this.progress = h("p", { class: "progress muted" });
    this.stopButton = h("button", { class: "danger", onclick: () => this.stop(),
      disabled: true }, "Stop this job");
    this.links = h("span", { class: "links" });
    this.message = h("p", { class: "error", role: "alert" });
    const head = h("div", { class: "job-head" }, this.title, this.stateEl,
      h("div", { class: "row" }, this.readOnly ? null : this.stopButton, this.links),
      this.progress, this.message);
    const fig8 = h("div", { class: "grid-2" });
    const fig9 = h("div", { class: "grid-2" });
    const fig7 = h("div");
    this.root.append(head,
      h("figure", { class: "fig fig8" }, this.fig8Caption = h("figcaption", {}), fig8),
      h("figure", { class: "fig fig9" }, h("figcaption", {},
        "Scanner-frame velocities v and ω (Fig. 9)"), fig9),
      h("figure", { class: "fig fig7" }, h("figcaption", {},
        "Path of the sample's centroid (Fig. 7)"), fig7),
      h("figure", { class: "fig table2" }, h("figcaption", {},
        "Errors in the form of the paper's TABLE II (e = reference − current)"),
      this.table = h("table", { class: "table2" })));
    // Rows tx|θux, ty|θuy, tz|θuz: translations left, rotations right, as the paper's Fig. 8.
    this.errorCharts = [0, 3, 1, 4, 2, 5].map((k) => {
      const t = k < 3;
      const name = t ? `t${AXES[k]}` : `θu${AXES[k - 3]}`;
      const chart = new LineChart(fig8, {
        title: `e ${name}`,
        series: [{ label: name, color: COLORS[k % 3] }],
        unit: t ? lengthUnit : "deg",
        height: 130,
      });
      chart.canvas.dataset.dof = name;
      return [k, chart];
    });
    this.velocity = new LineChart(fig9, { title: "v", unit: speedUnit,
      series: AXES.map((a, i) => ({ label: `v${a}`, color: COLORS[i] })) });
    this.angular = new LineChart(fig9, { title: "ω", unit: "deg/s",
      series: AXES.map((a, i) => ({ label: `ω${a}`, color: COLORS[i] })) });
    this.path = new PathChart(fig7, { title: "centroid" });
    this.charts = [...this.errorCharts.map(([, c]) => c), this.velocity, this.angular, this.path];
  }

  /** Show a job (its row from the API) and follow it to its end. */
  async show(job) {
    this.job = job;
    this.rows = [];
    this.charts.forEach((c) => c.clear());
    this.title.textContent = `Servo job ${job.id}`;
    this.root.dataset.jobId = String(job.id);
    const bands = [job.params.tol_t_mm, job.params.tol_r_deg];
    this.errorCharts.forEach(([k, c]) => { c.band = bands[k < 3 ? 0 : 1] ?? null; });
    this.fig8Caption.textContent = "Error e = reference − current for each DoF versus " +
      `iteration (the paper's Fig. 8)${bands[0] ? "; the green band is the tolerance" : ""}`;
    this.setState(job.state, job.reason);
    this.renderTable();
    try {
      this.reference = await get(`biopsies/${job.biopsy_id}`, { signal: this.abort.signal });
      const T = this.reference.T_oct_sample;
      this.path.setTarget([T[0][3], T[1][3], T[2][3]]);
      if (TERMINAL.has(job.state)) {
        const trace = await get(`jobs/${job.id}/trace`, { signal: this.abort.signal });
        trace.rows.forEach((r) => this.addRow(r));
        await this.finish();
      } else {
        await followEvents(`jobs/${job.id}/events`, {
          signal: this.abort.signal,
          isDone: () => TERMINAL.has(this.job.state),
          onEvent: (ev) => this.onEvent(ev),
        });
      }
    } catch (exc) {
      if (exc.name !== "AbortError") this.message.textContent = exc.message;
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
    this.progress.textContent = `iteration ${r.iteration + 1} · ${num(r.time_s, 1)} s · ` +
      `${r.n_points} surface points`;
    this.root.dataset.iterations = String(this.rows.length);
    if (!this.tablePending) { // the table follows the run, once per frame at most
      this.tablePending = true;
      requestAnimationFrame(() => { this.tablePending = false; this.renderTable(); });
    }
  }

  setState(state, reason) {
    this.stateEl.textContent = stateWords(state, reason);
    this.stateEl.dataset.state = state;
    this.root.dataset.state = state;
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
    const job = this.job;
    fill(this.links,
      h("a", { href: `#/jobs/${job.id}` }, "job page"), " · ",
      h("a", { href: `/api/v1/jobs/${job.id}/trace?format=csv`, download: "" }, "trace (CSV)"),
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

  renderTable() {
    const job = this.job;
    const first = this.rows[0]?.error;
    const final = job?.error ?? this.rows[this.rows.length - 1]?.error;
    const ref = this.reference?.pose;
    // The paper: reference = initial pose + initial error, component by component.
    const minus = (a, b) => (a && b ? a.map((v, i) => v - b[i]) : null);
    const rows = [
      ["reference pose", ref, false],
      ["initial pose", minus(ref, first), false],
      ["reached pose", TERMINAL.has(job?.state) ? minus(ref, final) : null, false],
      ["initial error", first, true],
      [TERMINAL.has(job?.state) ? "final error" : "current error", final, true],
    ];
    const head = h("tr", {}, h("th", {}, "measure"),
      AXES.map((a) => h("th", {}, `t${a} (mm)`)), h("th", {}, "|t| mean ± std (mm)"),
      AXES.map((a) => h("th", {}, `θu${a} (°)`)), h("th", {}, "|θu| mean ± std (°)"));
    const body = rows.map(([name, v, stats]) => h("tr", { dataset: { row: name } },
      h("th", { scope: "row" }, name),
      [0, 1, 2].map((i) => h("td", {}, v ? num(v[i], 4) : "–")),
      h("td", {}, v && stats ? meanStdAbs(v.slice(0, 3)).map((x) => num(x, 4)).join(" ± ") : ""),
      [3, 4, 5].map((i) => h("td", {}, v ? num(v[i], 3) : "–")),
      h("td", {}, v && stats ? meanStdAbs(v.slice(3)).map((x) => num(x, 3)).join(" ± ") : "")));
    const p = job?.params ?? {};
    const caption = h("caption", {}, job ? [
      `${p.method ?? ""} · ${gainWords("λt", p.lambda_t)}, ${gainWords("λr", p.lambda_r)} · `,
      p.tol_t_mm === null || p.tol_t_mm === undefined ? "the method's default tolerances · "
        : `tolerance ${num(p.tol_t_mm * 1000, 1)} µm, ${num(p.tol_r_deg, 3)}° · `,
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
