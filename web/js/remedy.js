// Every failure in words with what to do about it, and the button for it where one exists:
// home the robot (an axis at its limit), clear the fault (an emergency stop), try again.
// The server's own sentence comes first; the remedy is matched on the problem's kind (its
// RFC 9457 type) or, for a job's reason, on the words the servo loop uses.

import { h } from "./dom.js";
import { clearFault, homeRobot, moveBlocked } from "./robot.js";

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
  { id: "servo", match: /stopped decreasing|oscillat|diverg|growing|too noisy|max(imum)? iterations|not converged after/i,
    todo: "Start again: with a larger tolerance, method PCA + ICP, or lower gains.",
    actions: ["retry"] },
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
 * @param repeat  false where the sentence is on screen already (a job's state line)
 */
export function remedyBox(app, { text, kind = "", retry = null, heading = "What happened",
  repeat = true }) {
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
    } else if (a === "retry" && retry) {
      buttons.push(h("button", { type: "button", class: "remedy-retry", onclick: retry.run },
        retry.label ?? "Try again"));
    }
  }
  return h("div", { class: "remedy", role: "alert", dataset: { remedy: rule?.id ?? "none" } },
    repeat ? h("p", {}, h("strong", {}, `${heading}: `), text) : null,
    rule ? h("p", {}, h("strong", {}, "What to do: "), rule.todo) : null,
    buttons.length ? h("div", { class: "row" }, buttons) : null);
}
