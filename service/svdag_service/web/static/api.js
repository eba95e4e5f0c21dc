// The service's API from the browser: the API key (kept in this browser's localStorage,
// sent as `Authorization: Bearer KEY`) and problem+json errors as exceptions.

const KEY = "svdag.key";

export function apiKey() {
  return localStorage.getItem(KEY) || "";
}

export function setApiKey(key) {
  if (key) localStorage.setItem(KEY, key);
  else localStorage.removeItem(KEY);
}

export function authHeaders(extra = {}) {
  const key = apiKey();
  return key ? { ...extra, Authorization: `Bearer ${key}` } : { ...extra };
}

/** An answer of 4xx/5xx: `status` and the problem's `detail`. */
export class ApiError extends Error {
  constructor(status, detail, body = null) {
    super(detail);
    this.status = status;
    this.body = body;
  }
}

export async function problem(response) {
  let detail = `${response.status} ${response.statusText}`;
  let body = null;
  try {
    body = await response.json();
    if (body && body.detail) detail = String(body.detail);
  } catch {
    // not JSON: the status line says it
  }
  return new ApiError(response.status, detail, body);
}

/** fetch() with the key; throws ApiError for an error answer. */
export async function request(path, options = {}) {
  let response;
  try {
    response = await fetch(path, { ...options, headers: authHeaders(options.headers || {}) });
  } catch (err) {
    throw new ApiError(0, `the service cannot be reached (${err.message})`);
  }
  if (!response.ok) throw await problem(response);
  return response;
}

export async function getJSON(path) {
  return (await request(path)).json();
}

/** An object URL of what `path` answers (for <img> and downloads that need the key). */
export async function objectURL(path) {
  const response = await request(path);
  return URL.createObjectURL(await response.blob());
}
