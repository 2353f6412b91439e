// Every failure in words with what to do about it, and the button for it where one exists:
// home the robot (an axis at its limit), clear the fault (an emergency stop), try again.
// The server's own sentence comes first; the remedy is matched on the problem's kind (its
// RFC 9457 type) or, for a job's reason, on the words the servo loop uses.

import { h } from "./dom.js";
import { clearFault, homeRobot, moveBlocked } from "./robot.js";

/** PCA + ICP where a job used PCA alone (the finer estimate); nothing where it used it. */
const otherMethod = (params) => (params?.method === "pca" ? ", or method PCA + ICP" : "");

const RULES = [
  { id: "connection", match: /does not answer|stream dropped|failed to fetch|network/i,
    todo: "Check that octservo is running and that this computer reaches it, then reconnect " +
      "(a running job goes on on the server meanwhile).", actions: ["retry"] },
  { id: "workspace", match: /outside-workspace|hexapod's workspace|travel limit/i,
    todo: "Home the robot, re-mount the sample closer to where its reference was taken " +
      "(simulator: put the sample back), then reposition again.", actions: ["home"] },
  { id: "envelope", match: /safety envelope/i,
    todo: "Re-mount the sample closer to its reference pose, or home the robot and start again.",
    actions: ["home"] },
  { id: "fault", match: /hexapod-fault|emergency stop|faulted/i,
    todo: "Check that nothing is in the way, then clear the hexapod fault (operator or admin).",
    actions: ["clear-fault"] },
  { id: "busy", match: /rig-busy|rig is busy/i,
    todo: "Wait for the running operation to end, or stop its job, then try again.", actions: [] },
  { id: "not-in-view", match: /sample-not-in-view|not fully in view|surface points were segmented/i,
    todo: "Put the sample fully inside the field of view (simulator: put the sample back), then " +
      "acquire again.", actions: [] },
  // The servo loop's verdicts, each with its own advice (the words its remedy() adds, as
  // ServoLoop ends the job): what the job could change, never the method it already used.
  { id: "servo", verdict: "diverging", match: /diverg|error grew|not converging/i,
    todo: (p) => "Check the hand-eye calibration and how the sample is mounted, then start " +
      `again; if it diverges again, with lower gains${otherMethod(p)}.`,
    actions: ["retry", "retry-lower-gains"] },
  { id: "servo", verdict: "oscillating", match: /oscillat/i,
    todo: (p) => "Start again with lower gains (λΔt ≤ 1 gives no overshoot)" +
      `${otherMethod(p)}.`, actions: ["retry-lower-gains", "retry"] },
  { id: "servo", verdict: "stalled", match: /stopped decreasing|too noisy/i,
    todo: (p) => `Start again with a larger tolerance${otherMethod(p)}, or check that the ` +
      "robot follows its commands.", actions: ["retry-larger-tolerance", "retry"] },
  { id: "servo", verdict: "iterations", match: /max(imum)? iterations|not converged after/i,
    todo: (p) => "Start again: with more iterations allowed, a larger tolerance" +
      `${otherMethod(p)}.`, actions: ["retry", "retry-larger-tolerance"] },
  { id: "device", match: /:device$|not connected|did not answer|scanner failed/i,
    todo: "Check the device's connection and power; an admin restarts octservo if it stays down.",
    actions: ["retry"] },
];

/** The rule for a problem kind (ApiError.problem.type) and/or a sentence. */
export function remedyFor({ kind = "", text = "" }) {
  const key = `${kind} ${text}`;
  return RULES.find((r) => r.match.test(key)) ?? null;
}

/**
 * A box: what happened (the server's words), what to do, and buttons.
 * @param retry  optional {label, run}: the button for trying the same thing again
 * @param retries  optional {same, "lower-gains", "larger-tolerance"}: a failed job's ways of
 *   trying again ({label, run} each; retry.js), shown where the remedy names them
 * @param params  the failed job's params (the advice fits its settings)
 * @param repeat  false where the sentence is on screen already (a job's state line)
 */
export function remedyBox(app, { text, kind = "", retry = null, retries = {}, params = null,
  heading = "What happened", repeat = true }) {
  const rule = remedyFor({ kind, text });
  if (!rule && !repeat) return h("span", { class: "remedy-none" });
  const buttons = [];
  const blocked = moveBlocked(app, app.devices);
  for (const a of rule?.actions ?? []) {
    if (a === "home") {
      buttons.push(h("button", { type: "button", class: "primary remedy-home",
        disabled: Boolean(blocked), title: blocked, onclick: () => homeRobot(app) },
      "Home the robot"));
    } else if (a === "clear-fault") {
      const who = app.allows("operator") ? "" : "needs the operator role (an operator or admin may)";
      buttons.push(h("button", { type: "button", class: "primary remedy-clear",
        disabled: Boolean(who) || !app.devices?.hexapod.fault,
        title: who || (app.devices?.hexapod.fault ? "" : "the hexapod is not faulted now"),
        onclick: () => clearFault(app) }, "Clear the hexapod fault"));
    } else if (a === "retry" && (retries.same ?? retry)) {
      const r = retries.same ?? retry;
      buttons.push(h("button", { type: "button", class: "remedy-retry", onclick: r.run },
        r.label ?? "Try again"));
    } else if (a.startsWith("retry-") && retries[a.slice(6)]) {
      const r = retries[a.slice(6)];
      buttons.push(h("button", { type: "button", class: `remedy-${a}`, onclick: r.run }, r.label));
    }
  }
  const todo = typeof rule?.todo === "function" ? rule.todo(params) : rule?.todo;
  return h("div", { class: "remedy", role: "alert",
    dataset: { remedy: rule?.id ?? "none", verdict: rule?.verdict ?? "" } },
    repeat ? h("p", {}, h("strong", {}, `${heading}: `), text) : null,
    rule ? h("p", {}, h("strong", {}, "What to do: "), todo) : null,
    buttons.length ? h("div", { class: "row" }, buttons) : null);
}
