// Streaming a .svdag file (docs/format.md) level by level with Range requests: the
// header first, then the payload's levels, root first, in groups of at least
// `minChunkBytes`, so that a coarse DAG can be drawn at once and refined as deeper levels
// arrive. The browser caches the answers (the file's ETag and Cache-Control).

import { ApiError, request } from "./api.js";

const MAGIC = [0x53, 0x56, 0x44, 0x41, 0x47, 0x0d, 0x0a, 0x1a]; // "SVDAG\r\n\x1a"
const FIRST_BYTES = 16384; // one request holds the preamble and header of most files
export const VERSIONS = [1, 2]; // the payload follows the header in both

/** Bytes first..last (inclusive) of the file at `url`: an ArrayBuffer. */
export async function fetchRange(url, first, last) {
  const response = await request(url, { headers: { Range: `bytes=${first}-${last}` } });
  const body = await response.arrayBuffer();
  if (response.status === 206) return { body, size: rangeSize(response) };
  // A server that ignores Range sends the whole file.
  return { body: body.slice(first, last + 1), size: body.byteLength };
}

function rangeSize(response) {
  const match = /\/(\d+)$/.exec(response.headers.get("Content-Range") || "");
  return match ? Number(match[1]) : null;
}

/** The file's header: {header, payloadStart (bytes), size (bytes of the file)}. */
export async function readHeader(url) {
  let { body, size } = await fetchRange(url, 0, FIRST_BYTES - 1);
  const bytes = new Uint8Array(body);
  if (bytes.length < 16 || MAGIC.some((b, i) => bytes[i] !== b)) {
    throw new ApiError(0, "this is not a .svdag file (bad magic)");
  }
  const view = new DataView(body);
  const high = view.getUint32(12, true);
  const length = view.getUint32(8, true);
  if (high !== 0 || length % 8 !== 0) throw new ApiError(0, "bad .svdag header length");
  if (16 + length > bytes.length) {
    ({ body, size } = await fetchRange(url, 0, 16 + length - 1));
  }
  const text = new TextDecoder().decode(new Uint8Array(body, 16, length));
  const header = JSON.parse(text);
  if (header.format !== "svdag" || !VERSIONS.includes(header.version)) {
    throw new ApiError(0, `unsupported .svdag version ${header.version}`);
  }
  return { header, payloadStart: 16 + length, size };
}

/**
 * The requests that load the levels that fit in `capacityWords` words: a list of
 * {first, last, offset, words} (levels first..last, payload words offset..offset+words-1),
 * each at least `minChunkBytes` unless it is the last; and `fits`, the levels that fit.
 */
export function planChunks(levels, capacityWords, minChunkBytes) {
  let fits = 0;
  while (fits < levels.length) {
    const level = levels[fits];
    if (level.offset + level.words > capacityWords) break;
    fits += 1;
  }
  const chunks = [];
  let start = 0;
  for (let i = 0; i < fits; i += 1) {
    const words = levels[i].offset + levels[i].words - levels[start].offset;
    if (4 * words >= minChunkBytes || i === fits - 1) {
      chunks.push({ first: start, last: i, offset: levels[start].offset, words });
      start = i + 1;
    }
  }
  return { chunks, fits };
}

/** The payload words of one chunk, a Uint32Array (little-endian, as every browser is). */
export async function fetchChunk(url, payloadStart, chunk) {
  if (chunk.words === 0) return new Uint32Array(0);
  const first = payloadStart + 4 * chunk.offset;
  const { body } = await fetchRange(url, first, first + 4 * chunk.words - 1);
  if (body.byteLength !== 4 * chunk.words) {
    throw new ApiError(0, `levels ${chunk.first}..${chunk.last}: ${body.byteLength} bytes, not ${4 * chunk.words}`);
  }
  return new Uint32Array(body);
}
