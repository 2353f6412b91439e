// The fault banner at the top of every page (under the header, in the page's flow: it
// covers nothing): a hexapod fault, a device not connected, an axis near its travel limit,
// or a server that does not answer — each with the action that clears it, who may take it,
// and its button.

import { fill, h } from "./dom.js";
import { num, sentence } from "./format.js";
import { clearFault, homeRobot, moveBlocked } from "./robot.js";

const WHO = "an operator or admin may";

function who(app) {
  return app.allows("operator") ? `${WHO} (you may)` : `${WHO}; you are signed in as ${app.session.role}`;
}

function line(kind, head, text, todo, button) {
  return h("div", { class: `banner-line ${kind}`, role: kind === "fault" ? "alert" : "status",
    dataset: { banner: kind } },
  h("strong", { class: "banner-head" }, head), h("span", {}, text),
  h("span", { class: "banner-todo" }, todo), button);
}

export function mountBanner(el, app) {
  const render = (d, err) => {
    if (!app.session) return fill(el);
    const lines = [];
    if (err) {
      // One sentence of what happened, one of what to do: the request's own words ("the
      // server does not answer; check that octservo is running") would say both twice.
      const silent = !(err.status > 0);
      lines.push(line("fault", "NO CONNECTION", silent ? "The server does not answer."
        : `The devices could not be read: ${sentence(err.message)}`,
      "Check that octservo is running; the page retries by itself."));
    }
    if (d?.hexapod.fault) {
      const why = app.allows("operator") ? "" : "needs the operator role (an operator or admin may)";
      lines.push(line("fault", "HEXAPOD FAULT", `${sentence(d.hexapod.fault)} The robot will not move and no job can run.`,
        `To clear: check that nothing is in the way, then clear the fault — ${who(app)}.`,
        h("button", { type: "button", class: "primary banner-clear", disabled: Boolean(why), title: why,
          onclick: () => clearFault(app) }, "Clear the hexapod fault")));
    }
    for (const [name, dev] of [["scanner", d?.scanner], ["hexapod", d?.hexapod]]) {
      if (dev && !dev.connected) {
        lines.push(line("fault", `${name.toUpperCase()} NOT CONNECTED`, `The ${name} does not answer.`,
          "Check its cable and power; an admin restarts octservo if it stays down."));
      }
    }
    const near = (d?.robot?.workspace ?? []).filter((a) => a.near_limit);
    if (near.length && !d.hexapod.fault) {
      const blocked = moveBlocked(app, d);
      lines.push(line("warn", "NEAR A TRAVEL LIMIT",
        near.map((a) => `${a.axis} is ${num(a.room, a.unit === "mm" ? 2 : 1)} ${a.unit === "mm" ? "mm" : "°"} from its limit`)
          .join("; ") + ": a repositioning may have no room to move that way.",
        `To clear: home the robot, then put the sample back — ${who(app)}.`,
        h("button", { type: "button", class: "banner-home", disabled: Boolean(blocked), title: blocked,
          onclick: () => homeRobot(app) }, "Home the robot")));
    }
    el.dataset.state = lines.some((l) => l.dataset.banner === "fault") ? "fault"
      : lines.length ? "warn" : "clear";
    fill(el, lines);
  };
  return app.onDevices(render);
}
