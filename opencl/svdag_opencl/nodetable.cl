// A hash table of DAG node keys: the distinct keys of one level, each with a
// dense id, for the bottom-up reduction (see service/svdag_service/builder/nodetable.py).
//
// A key is WIDTH 32-bit words (2 for a leaf's 64-bit mask, 8 for an interior
// node's child slots). The table is open addressing with linear probing:
//   slots[s]  EMPTY_SLOT (-1, passed by the host with -D), an id >= 0 (the key is
//             rows[id]), or, while a batch is inserted, CLAIM(i): batch item i
//             claimed the slot (its key is batch[i]); the host turns claims into
//             ids after the batch.
//   rows      the key of each id, WIDTH words each.
// Keys are always compared whole: the hash only says where to look.

#include "common.h"

#ifndef WIDTH
#define WIDTH 8
#endif
#ifndef PROBE_GROUP
#define PROBE_GROUP 16
#endif

#define CLAIM(i) (-2 - (int)(i))
#define CLAIMANT(s) ((uint)(-2 - (s)))

// Compare-and-swap through the compiler builtin (PoCL calls OpenCL's atomic_cmpxchg
// as a function: common.h). Returns the slot's value before the call.
inline int cas(__global int *slot, int expected, int desired) {
    __atomic_compare_exchange_n(slot, &expected, desired, false, __ATOMIC_RELAXED,
                                __ATOMIC_RELAXED);
    return expected;
}

inline uint hash_key(__global const uint *key) {
    // 64-bit multiply-xorshift mixing of the words, folded to 32 bits.
    ulong h = 0x243F6A8885A308D3UL;
    for (int w = 0; w < WIDTH; ++w) {
        h ^= key[w];
        h *= 0x9E3779B97F4A7C15UL;
        h ^= h >> 29;
    }
    h *= 0xBF58476D1CE4E5B9UL;
    h ^= h >> 32;
    return (uint)h;
}

inline bool same_key(__global const uint *a, __global const uint *b) {
    bool same = true;
    for (int w = 0; w < WIDTH; ++w) same &= a[w] == b[w];
    return same;
}

// Find or claim the slot of each batch key. On return result[i] is the id of
// an equal key already in the table, or CLAIM(j): batch item j (perhaps i
// itself) holds the first claim on this key; where[i] is the slot.
// The host keeps the load at most 1/2, so every probe sequence ends.
//
// A work-item takes PROBE_GROUP consecutive keys. The probes are memory-bound (a
// random slot, then the random row it points at): the first slot of every key is
// read, and the row it names prefetched, before any key is compared, so that the
// cache misses of the group overlap instead of following one another.
__kernel void probe(__global int *slots,
                    uint mask,
                    __global const uint *rows,
                    __global const uint *batch,
                    uint m,
                    __global int *result,
                    __global uint *where) {
    const uint first = get_global_id(0) * PROBE_GROUP;
    if (first >= m) return;
    const uint count = m - first < PROBE_GROUP ? m - first : PROBE_GROUP;
    uint start[PROBE_GROUP];
    int held[PROBE_GROUP];
    for (uint k = 0; k < count; ++k) start[k] = hash_key(batch + (size_t)(first + k) * WIDTH) & mask;
    for (uint k = 0; k < count; ++k) held[k] = slots[start[k]];
    for (uint k = 0; k < count; ++k)
        if (held[k] >= 0) __builtin_prefetch(rows + (size_t)held[k] * WIDTH);
    for (uint k = 0; k < count; ++k) {
        const uint i = first + k;
        __global const uint *key = batch + (size_t)i * WIDTH;
        uint s = start[k];
        int h = held[k];
        for (;;) {
            if (h == EMPTY_SLOT) {
                h = cas(&slots[s], EMPTY_SLOT, CLAIM(i));
                if (h == EMPTY_SLOT) {
                    result[i] = CLAIM(i);
                    where[i] = s;
                    break;
                }
            }
            __global const uint *other =
                h >= 0 ? rows + (size_t)h * WIDTH : batch + (size_t)CLAIMANT(h) * WIDTH;
            if (same_key(key, other)) {
                result[i] = h;
                where[i] = s;
                break;
            }
            s = (s + 1) & mask;
            h = slots[s];
        }
    }
}

// Make each batch key that won its claim a table entry: the next id (the
// order among a batch's new keys is arbitrary; the reducer numbers the final
// DAG canonically), stored in its slot and in rows.
__kernel void publish(__global int *slots,
                      __global uint *rows,
                      __global const uint *batch,
                      __global const int *result,
                      __global const uint *where,
                      __global int *new_id,
                      __global uint *count,
                      uint m) {
    const uint i = get_global_id(0);
    if (i >= m) return;
    if (result[i] != CLAIM(i)) return;
    const uint id = counter_next(count);
    new_id[i] = (int)id;
    slots[where[i]] = (int)id;
    for (int w = 0; w < WIDTH; ++w) rows[(size_t)id * WIDTH + w] = batch[(size_t)i * WIDTH + w];
}

// The id of every batch key: found in the table, or its claimant's new id.
__kernel void resolve(__global const int *result,
                      __global const int *new_id,
                      __global int *ids,
                      uint m) {
    const uint i = get_global_id(0);
    if (i >= m) return;
    const int r = result[i];
    ids[i] = r >= 0 ? r : new_id[CLAIMANT(r)];
}

// Put ids 0 .. n - 1 (distinct keys) into an empty, larger table.
__kernel void reinsert(__global int *slots, uint mask, __global const uint *rows, uint n) {
    const uint id = get_global_id(0);
    if (id >= n) return;
    uint s = hash_key(rows + (size_t)id * WIDTH) & mask;
    while (cas(&slots[s], EMPTY_SLOT, (int)id) != EMPTY_SLOT) s = (s + 1) & mask;
}
