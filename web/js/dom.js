// A tiny DOM builder. Text always goes in as text nodes (never HTML), so a patient id or
// an error message from the server cannot inject markup.

/**
 * h("button", {class: "primary", onclick: fn, disabled: true}, "Start")
 * Attributes: class, text, dataset (object), on<event> (listener), style is not supported
 * (the page's Content-Security-Policy forbids inline styles); booleans set/unset the attribute.
 */
export function h(tag, attrs = {}, ...children) {
  const el = document.createElement(tag);
  for (const [key, value] of Object.entries(attrs ?? {})) {
    if (value === undefined || value === null || value === false) continue;
    if (key === "class") el.className = value;
    else if (key === "text") el.textContent = value;
    else if (key === "dataset") Object.assign(el.dataset, value);
    else if (key.startsWith("on") && typeof value === "function") {
      el.addEventListener(key.slice(2), value);
    } else if (key === "value") el.value = value;
    else if (value === true) el.setAttribute(key, "");
    else el.setAttribute(key, String(value));
  }
  append(el, children);
  return el;
}

function append(el, children) {
  for (const child of children.flat(Infinity)) {
    if (child === undefined || child === null || child === false) continue;
    el.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
}

/** Replace an element's children. */
export function fill(el, ...children) {
  el.replaceChildren();
  append(el, children);
  return el;
}

/** A labelled form field: h("label") around a caption and its input. */
export function field(caption, input, hint) {
  return h("label", { class: "field" }, h("span", { class: "caption" }, caption), input,
    hint ? h("span", { class: "hint" }, hint) : null);
}

/** A <dl> of [term, value] pairs. */
export function facts(pairs) {
  return h("dl", { class: "facts" },
    pairs.filter(Boolean).map(([k, v]) => [h("dt", {}, k), h("dd", {}, v)]));
}
