// What an operator does to the robot from anywhere in the console (the fault banner, the
// devices panel, a failed job, a biopsy): clear a fault, home, jog, go to a biopsy's axes.
// Every move is confirmed first; every outcome is said in a toast, with its remedy.

import { post } from "./api.js";
import { confirmMove } from "./dialog.js";
import { inFormWords } from "./fields.js";
import { num, sentence } from "./format.js";

export const AXES = ["X", "Y", "Z", "U", "V", "W"];
const unitOf = (i) => (i < 3 ? "mm" : "°");
export const qWords = (q) => q.map((v, i) => `${AXES[i]} ${num(v, i < 3 ? 3 : 2)} ${unitOf(i)}`)
  .join(" · ");

/** Why the signed-in user may not move the robot now, or "" (the button's title). */
export function moveBlocked(app, d) {
  if (!app.allows("operator")) return "needs the operator role (an operator or admin may)";
  if (d?.hexapod.fault) return "the hexapod is faulted: clear the fault first";
  if (d?.busy) return `the rig is busy: ${d.busy}`;
  return "";
}

async function act(app, work, ok, failed, key, labels = {}) {
  app.dismiss(key); // a new try: the last one's words go
  try {
    const r = await work();
    app.toast(ok, "ok", { key });
    return r ?? true;
  } catch (exc) {
    app.toast(`${failed}: ${inFormWords(exc.message, labels)}`, "error", { key });
    return null;
  } finally {
    app.refreshDevices();
  }
}

/** Clearing a fault lets the robot move again: confirmed like a move. */
export async function clearFault(app) {
  const go = await confirmMove({
    title: "Clear the hexapod fault?",
    lines: ["The hexapod accepts moves again: a repositioning may start and the robot may be " +
      "homed or jogged.", "Check first that nothing is in the way of the platform and that " +
      "what stopped it (an emergency stop, a collision) is dealt with."],
    pairs: app.devices?.hexapod.fault ? [["Fault", sentence(app.devices.hexapod.fault)]] : null,
    confirm: "Clear the fault",
  });
  if (!go) return null;
  return act(app, () => post("robot/clear-fault"),
    "The hexapod fault is cleared: it may move again.", "Could not clear the fault",
  "hexapod-fault");
}

export async function homeRobot(app) {
  const go = await confirmMove({
    title: "Move the robot to its home pose?",
    lines: ["Every axis goes back to 0 (the platform level and centred).",
      "The sample moves with the platform: afterwards put it back or take a new reference."],
    pairs: [["Commanded axes", qWords([0, 0, 0, 0, 0, 0])]],
    confirm: "Home the robot",
  });
  if (!go) return null;
  return act(app, () => post("robot/home"),
    "The robot is home: put the sample back or take a new reference.", "Could not home the robot",
  "robot-move");
}

export async function goToBiopsy(app, biopsy) {
  const go = await confirmMove({
    title: `Move the robot to biopsy ${biopsy.id}'s pose?`,
    lines: ["The hexapod goes back to the axes it stood at when this biopsy was acquired.",
      "The sample moves with the platform."],
    pairs: [["Commanded axes", qWords(biopsy.robot_q)]],
    confirm: "Move the robot",
  });
  if (!go) return null;
  return act(app, () => post(`robot/go-to-biopsy/${biopsy.id}`),
    `The robot is at biopsy ${biopsy.id}'s pose.`, "Could not move the robot", "robot-move");
}

/** A jog of one degree of freedom: k in 0..5 (t x/y/z mm, θu x/y/z °), by `step`. */
export async function jog(app, k, step) {
  const name = k < 3 ? `t ${"xyz"[k]}` : `θu ${"xyz"[k - 3]}`;
  const unit = k < 3 ? "mm" : "°";
  const go = await confirmMove({
    title: `Jog the robot ${step > 0 ? "+" : ""}${step} ${unit} in ${name}?`,
    lines: ["A small step of the platform's pivot in the hexapod's base frame; the sample moves with it."],
    confirm: "Jog",
  });
  if (!go) return null;
  const t = [0, 0, 0];
  const r = [0, 0, 0];
  (k < 3 ? t : r)[k % 3] = step;
  return act(app, () => post("robot/jog", { translation_mm: t, rotation_deg: r }),
    `Jogged ${name} by ${step} ${unit}.`, "Could not jog the robot", "robot-move",
  { translation_mm: "Jog step", rotation_deg: "Jog step" });
}
