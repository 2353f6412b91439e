// The REST API as the console uses it: same-origin fetches that carry the HttpOnly session
// cookie (the page never sees the token), problem+json errors turned into sentences, and a
// Server-Sent Events reader on fetch (it reports HTTP errors, which EventSource cannot).

export const API = "/api/v1";

/** An error answered by the API (RFC 9457 problem) or a failed request. */
export class ApiError extends Error {
  constructor(status, detail, problem = null) {
    super(detail);
    this.status = status;
    this.problem = problem;
  }
}

const listeners = { unauthorized: [] };
/** Called with the ApiError of any 401: the console goes back to its login. */
export function onUnauthorized(fn) {
  listeners.unauthorized.push(fn);
}

function describe(status, body) {
  // A problem's detail says what happened and what to do (a validation problem's names its
  // fields, limits and values itself: its errors[] would only repeat them).
  if (body && typeof body === "object" && body.detail) return body.detail;
  return `the server answered ${status}`;
}

async function errorOf(response) {
  let body = null;
  try {
    body = await response.json();
  } catch {
    // not JSON: describe() falls back to the status
  }
  const err = new ApiError(response.status, describe(response.status, body), body);
  if (response.status === 401) listeners.unauthorized.forEach((fn) => fn(err));
  return err;
}

/** fetch() of an API path; JSON in and out. Resolves to the body (null for 204). */
export async function request(method, path, { json, headers = {}, signal, raw = false } = {}) {
  const init = { method, headers: { Accept: "application/json", ...headers }, signal,
    credentials: "same-origin" };
  if (json !== undefined) {
    init.headers["Content-Type"] = "application/json";
    init.body = JSON.stringify(json);
  }
  let response;
  try {
    response = await fetch(path.startsWith("/") ? path : `${API}/${path}`, init);
  } catch (exc) {
    if (exc.name === "AbortError") throw exc;
    throw new ApiError(0, "the server does not answer; check that octservo is running");
  }
  if (!response.ok) throw await errorOf(response);
  if (raw) return response;
  if (response.status === 204) return null;
  return response.json();
}

export const get = (path, opts) => request("GET", path, opts);
export const post = (path, json, opts) => request("POST", path, { ...opts, json });
export const del = (path, opts) => request("DELETE", path, opts);
export const patch = (path, json, opts) => request("PATCH", path, { ...opts, json });

/** Log in with a token: the server answers with the HttpOnly session cookie. */
export async function logIn(token) {
  await request("POST", "session", { headers: { Authorization: `Bearer ${token}` } });
}

function parseBlock(block) {
  const ev = { id: null, event: "message", data: "" };
  const data = [];
  for (const line of block.split("\n")) {
    if (!line || line.startsWith(":")) continue;
    const i = line.indexOf(":");
    const name = i < 0 ? line : line.slice(0, i);
    let value = i < 0 ? "" : line.slice(i + 1);
    if (value.startsWith(" ")) value = value.slice(1);
    if (name === "data") data.push(value);
    else if (name === "id") ev.id = Number(value);
    else if (name === "event") ev.event = value;
  }
  if (!data.length) return null;
  ev.data = JSON.parse(data.join("\n"));
  return ev;
}

/**
 * Follow a job's event stream until it ends: onEvent({id, event, data}) per event. A dropped
 * connection is resumed after the last id received (Last-Event-ID), a few times, before it
 * gives up; onDrop(attempt, retries) before each new try, onOpen() once a stream answers.
 * Resolves when the server closes the stream after a terminal state.
 */
export async function followEvents(path, { onEvent, signal, isDone = () => false, retries = 5,
  onDrop = () => {}, onOpen = () => {} }) {
  let lastId = null;
  for (let attempt = 0; ; attempt++) {
    const idBefore = lastId;
    const headers = { Accept: "text/event-stream" };
    if (lastId !== null) headers["Last-Event-ID"] = String(lastId);
    try {
      const response = await request("GET", path, { headers, signal, raw: true });
      onOpen();
      const reader = response.body.pipeThrough(new TextDecoderStream()).getReader();
      let buffer = "";
      for (;;) {
        const { value, done } = await reader.read();
        if (done) break;
        buffer += value.replace(/\r\n?/g, "\n");
        let cut;
        while ((cut = buffer.indexOf("\n\n")) >= 0) {
          const ev = parseBlock(buffer.slice(0, cut));
          buffer = buffer.slice(cut + 2);
          if (ev) {
            if (ev.id !== null) lastId = ev.id;
            onEvent(ev);
          }
        }
      }
      if (isDone()) return;
    } catch (exc) {
      if (exc.name === "AbortError" || (exc instanceof ApiError && exc.status >= 400)) throw exc;
      if (attempt >= retries) throw exc;
    }
    if (signal?.aborted) return;
    if (lastId !== idBefore) attempt = 0; // it made progress: a fresh budget of retries
    onDrop(attempt + 1, retries); // said on screen: a live view must not freeze in silence
    await new Promise((resolve) => setTimeout(resolve, Math.min(4000, 250 * 2 ** attempt)));
  }
}
