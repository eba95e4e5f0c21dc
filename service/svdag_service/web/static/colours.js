// Colours of a version 2 file (docs/format.md "Version 2"): the `counts` and `colors`
// sections, fetched after the payload, and what the shader needs of them.
//
// A voxel's colour index (its place in the depth-first order) is the sum, over the
// interior nodes on its path, of the voxels of the node's children before the child
// taken (the pointer's *sibling prefix*), plus the set bits before its bit in its leaf
// (opencl/svdag_opencl/colors.h). `siblingPrefixes` finds the prefix of every child
// pointer slot of the payload, in the payload's own word indexing, from the counts.
//
// The viewer keeps every number in 32 bits: it takes the colours of DAGs of fewer than
// 2^32 voxels (every count and prefix is then below 2^32, every counts width 4) and
// streams of fewer than 2^29 bytes (every bit position below 2^32).

import { ApiError } from "./api.js";
import { fetchRange } from "./dag-stream.js";

export const MAX_VOXELS = 2 ** 32 - 2 ** 13; // (n + 2^k - 1 stays below 2^32 too)
export const MAX_STREAM_BYTES = 2 ** 29;

/** Why the viewer cannot show this DAG's colours, or null when it can (or it has none). */
export function colourLimit(header) {
  if (!header.colors) return null;
  if ((header.voxels || 0) >= MAX_VOXELS) {
    return "colours: not shown (the viewer takes DAGs of fewer than 2^32 voxels)";
  }
  const colors = section(header, "colors");
  if (colors && colors.length >= MAX_STREAM_BYTES) {
    return "colours: not shown (the colour stream exceeds the viewer's 512 MB)";
  }
  return null;
}

function section(header, name) {
  return (header.sections || []).find((s) => s.name === name) || null;
}

/** The bytes of section `name`: an ArrayBuffer. `areaStart`: A, the section area's byte. */
async function fetchSection(url, header, areaStart, name) {
  const s = section(header, name);
  if (!s) throw new ApiError(0, `the file has no ${name} section`);
  if (s.length === 0) return new ArrayBuffer(0);
  const first = areaStart + s.offset;
  const { body } = await fetchRange(url, first, first + s.length - 1);
  if (body.byteLength !== s.length) {
    throw new ApiError(0, `section ${name}: ${body.byteLength} bytes, not ${s.length}`);
  }
  return body;
}

/** {counts: per interior level a Uint32Array of its nodes' counts, stream: Uint32Array
 * of the SVCC stream's words}, fetched by Range after the payload. */
export async function fetchColours(url, header, payloadStart) {
  const areaStart = payloadStart + 8 * Math.ceil(header.payload_words / 2);
  const [countBytes, streamBytes] = await Promise.all([
    fetchSection(url, header, areaStart, "counts"),
    fetchSection(url, header, areaStart, "colors"),
  ]);
  const widths = header.counts.widths;
  if (widths.length !== Math.max(0, header.depth - 2)) {
    throw new ApiError(0, "the counts header does not list a width per interior level");
  }
  const counts = [];
  let at = 0;
  for (let level = 0; level < widths.length; level += 1) {
    const nodes = header.levels[level].nodes;
    if (widths[level] !== 4) throw new ApiError(0, `counts of level ${level}: not 4 bytes wide`);
    if (at + 4 * nodes > countBytes.byteLength) {
      throw new ApiError(0, "the counts section is short");
    }
    counts.push(new Uint32Array(countBytes, at, nodes));
    at += 8 * Math.ceil((4 * nodes) / 8);
  }
  // The stream as words, then two zero words (a field read takes two).
  const stream = new Uint32Array(Math.ceil(streamBytes.byteLength / 4) + 2);
  new Uint8Array(stream.buffer).set(new Uint8Array(streamBytes));
  return { counts, stream };
}

function popcount(x) {
  x -= (x >>> 1) & 0x55555555;
  x = (x & 0x33333333) + ((x >>> 2) & 0x33333333);
  return (Math.imul((x + (x >>> 4)) & 0x0f0f0f0f, 0x01010101) >>> 24);
}

/** Count of the node at word `ptr` of level `level` (an interior level's node index is
 * its place in storage order: `index` maps word offsets in the level to it). */
function childCount(words, levels, counts, leafLevel, level, ptr, index) {
  if (level === leafLevel) return popcount(words[ptr]) + popcount(words[ptr + 1]);
  const node = index[ptr - levels[level].offset];
  if (node < 0) throw new ApiError(0, `a pointer to word ${ptr} is not a node of level ${level}`);
  return counts[level][node];
}

/** Node index of each word of interior level `level` (-1: not a node's first word). */
function nodeIndex(words, level) {
  const index = new Int32Array(level.words).fill(-1);
  let at = 0;
  for (let n = 0; n < level.nodes; n += 1) {
    index[at] = n;
    at += 1 + popcount(words[level.offset + at] & 0xff);
  }
  return index;
}

/**
 * The sibling prefixes: a Uint32Array parallel to `words` (the whole payload), where
 * the slot of each child pointer of an interior node holds the voxels of the node's
 * children before it (0 elsewhere). One linear pass per interior level: along a node,
 * prefix(pointer i + 1) = prefix(pointer i) + count(child i).
 */
export function siblingPrefixes(words, header, counts) {
  const levels = header.levels;
  const leafLevel = header.depth - 2;
  const prefix = new Uint32Array(words.length);
  let index = leafLevel > 1 ? nodeIndex(words, levels[1]) : null;
  for (let level = 0; level < leafLevel; level += 1) {
    const { offset, nodes } = levels[level];
    const next = level + 2 < leafLevel ? nodeIndex(words, levels[level + 2]) : null;
    let at = offset;
    for (let n = 0; n < nodes; n += 1) {
      const children = popcount(words[at] & 0xff);
      let sum = 0;
      for (let i = 1; i <= children; i += 1) {
        prefix[at + i] = sum;
        sum += childCount(words, levels, counts, leafLevel, level + 1, words[at + i], index);
      }
      at += 1 + children;
    }
    index = next;
  }
  return prefix;
}

/** Where the stream's sections are (bit positions, the chunk size), for the shader's
 * uniforms: computed here exactly, the stream's u64 fields checked to fit 32 bits. */
export function streamLayout(stream) {
  const u64 = (w) => {
    if (stream[w + 1] !== 0) throw new ApiError(0, "the colour stream is too large for the viewer");
    return stream[w];
  };
  if (stream[0] !== 0x43435653) throw new ApiError(0, "the colors section is not an SVCC stream");
  const k = (stream[1] >>> 8) & 0xff;
  const n = u64(2);
  const blocks = u64(4);
  const chunks = Math.ceil(n / 2 ** k);
  const recordsByte = 32 + 8 * (2 * chunks + 1);
  const recordBits = 2 * k + 57;
  return {
    k,
    count: n,
    chunks,
    baseAt: 8 + 2 * (chunks + 1), // the word of weight_base[0]
    recordsBit: 8 * recordsByte,
    weightsBit: 8 * (recordsByte + Math.ceil((blocks * recordBits) / 8)),
  };
}
