// A form's fields bounded as the API bounds them (the minimum and maximum of the OpenAPI
// schema's property, read, never copied here), their out-of-range refused before a request
// in the form's own words, and the API's field paths ("body.translation_mm.0") turned into
// the form's labels ("Jog step") in the errors it answers.

import { num } from "./format.js";

/** The numeric branch of a property (a gain is a number or an adaptive gain's object; a
 * tolerance a number or null; a vector's items the first of prefixItems). */
function numeric(prop) {
  if (!prop || typeof prop !== "object") return null;
  if (prop.type === "number" || prop.type === "integer") return prop;
  for (const key of ["anyOf", "oneOf", "allOf"]) {
    for (const branch of prop[key] ?? []) {
      const n = numeric(branch);
      if (n) return n;
    }
  }
  if (prop.prefixItems?.length) return numeric(prop.prefixItems[0]);
  if (prop.items) return numeric(prop.items);
  return null;
}

/**
 * {min, max, exclusiveMin, exclusiveMax, integer} of a property in the API's unit, or null.
 */
export function boundsOf(prop) {
  const n = numeric(prop);
  if (!n) return null;
  return {
    min: n.minimum ?? n.exclusiveMinimum ?? null,
    max: n.maximum ?? n.exclusiveMaximum ?? null,
    exclusiveMin: n.exclusiveMinimum !== undefined,
    exclusiveMax: n.exclusiveMaximum !== undefined,
    integer: n.type === "integer",
  };
}

const tidy = (x) => String(Number(x.toPrecision(6)));

/**
 * Bound an input as the API bounds its property: min/max in the field's unit (`scale` from
 * the API's unit, e.g. 1000 for a tolerance in mm shown in µm); `symmetric` for a step whose
 * sign the buttons give (its magnitude bounded by the larger of |min|, |max|).
 */
export function bound(input, prop, { scale = 1, symmetric = false } = {}) {
  const b = boundsOf(prop);
  if (!b) return null;
  let { min, max } = b;
  if (symmetric) {
    const m = Math.max(Math.abs(min ?? 0), Math.abs(max ?? 0));
    [min, max] = [0, m];
    b.exclusiveMin = true; // a step of 0 moves nothing
  }
  const scaled = { ...b, min: min === null ? null : min * scale, max: max === null ? null : max * scale };
  if (scaled.min !== null) input.min = tidy(scaled.min);
  else input.removeAttribute("min");
  if (scaled.max !== null) input.max = tidy(scaled.max);
  else input.removeAttribute("max");
  input.dataset.bounded = "1";
  input._bounds = scaled;
  return scaled;
}

/** Why a bounded input's value will not do, in the form's words ("" when it will). */
export function outOfRange(input, label, unit = "") {
  if (input.value === "" || input.disabled) return "";
  const v = Number(input.value);
  const b = input._bounds;
  const u = unit ? (unit === "°" ? "°" : ` ${unit}`) : "";
  if (!Number.isFinite(v)) return `${label} must be a number`;
  if (!b) return "";
  const lo = b.min === null ? null : tidy(b.min);
  const hi = b.max === null ? null : tidy(b.max);
  const range = lo !== null && hi !== null ? `between ${lo}${u} and ${hi}${u}`
    : lo !== null ? `${b.exclusiveMin ? "above" : "at least"} ${lo}${u}` : `at most ${hi}${u}`;
  const low = b.min !== null && (b.exclusiveMin ? v <= b.min : v < b.min);
  const high = b.max !== null && (b.exclusiveMax ? v >= b.max : v > b.max);
  if (low || high) return `${label} must be ${range}; ${num(v, 3).replace(/\.?0+$/, "")}${u} is ${low ? "too small" : "too large"}`;
  if (b.integer && !Number.isInteger(v)) return `${label} must be a whole number`;
  return "";
}

/**
 * The API's words with its field paths replaced by the form's labels: `labels` maps a
 * field's name ("lambda_t", "translation_mm") to its label ("λt", "Jog step"), and the
 * request's names ("lambda_t · control_step_s") are replaced where they stand alone too.
 */
export function inFormWords(text, labels) {
  let out = String(text ?? "");
  out = out.replace(/\bbody\.([a-z_]+)(?:\.\d+)*/g, (m, name) => labels[name] ?? m);
  for (const [name, label] of Object.entries(labels)) {
    out = out.replace(new RegExp(`\\b${name}\\b`, "g"), label);
  }
  return out.replace(/^invalid request: /, "");
}
