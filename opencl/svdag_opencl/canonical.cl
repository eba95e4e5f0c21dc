// Canonical forms of interior DAG nodes under the 8 mirrors of the cube, one node a
// work-item: the device version of client/svdag/symmetric.py's canonical_interior (the
// numpy reference), for the symmetry-aware reduction
// (service/svdag_service/builder/canonical_device.py).
//
// Mirror m = mx | my << 1 | mz << 2 flips the cube along the axes of its bits. Seen
// through m, a node's child c sits in its slot c ^ m and is itself seen through its
// pointer's mirror t composed with m, t ^ m. A child whose subtree is invariant under
// the mirrors of its group G (a set of mirrors, bit g set when g is in it) is the
// same under t ^ m and t ^ m ^ g: the normalized mirror is the smallest of that coset.
//
// A slot's key is (child id + 1) << 3 | normalized mirror (0: no child). The canonical
// form of a node is, of its mirrored versions, the one with the smallest mirrored
// child mask, and among those (the candidates: one coset of the mask's own symmetry
// group, 1, 2, 4 or 8 mirrors) the lexicographically smallest 8 slot keys; ties go to
// the smallest mirror. The node's group is the set of candidate mirrors, relative to
// the first candidate, whose keys equal the first candidate's.

#include "common.h"
#include "mirrors.h"

// The smallest t ^ g over the mirrors g of the group `group` (an 8-bit set holding 0).
static inline uint coset_min(const uint group, const uint t) {
    uint best = t;
    for (uint g = 1; g < 8; ++g) {
        best = ((group >> g) & 1) ? min(best, t ^ g) : best;
    }
    return best;
}

// The 8 slot keys of the node seen through m (slot c: its child in slot c ^ m).
static inline void mirrored_keys(const uint *high, const uchar *group, const uchar *t,
                                 const uint m, uint *key) {
    for (uint c = 0; c < 8; ++c) {
        const uint s = c ^ m;
        key[c] = high[s] ? high[s] | coset_min(group[s], t[s] ^ m) : 0u;
    }
}

// Whether the 8 keys a come before b (lexicographically, slot 0 first).
static inline int keys_less(const uint *a, const uint *b) {
    for (int c = 0; c < 8; ++c) {
        if (a[c] != b[c]) {
            return a[c] < b[c];
        }
    }
    return 0;
}

// n nodes: masks[i], their children from first[i] (ids in the level below, node-major,
// child order) with the pointers' mirrors transforms[], and groups_below[id]. Out:
// keys[8 i ..] the canonical form's slot keys, mirror[i] the mirror that gives it,
// group[i] the node's invariance group.
kernel void canonical_forms(const int n, global const uchar *restrict masks,
                            global const uint *restrict first,
                            global const uint *restrict children,
                            global const uchar *restrict transforms,
                            global const uchar *restrict groups_below,
                            global uint *restrict keys, global uchar *restrict mirror,
                            global uchar *restrict group) {
    const int i = get_global_id(0);
    if (i >= n) {
        return;
    }
    const uint mask = masks[i];
    uint high[8];
    uchar child_group[8], t[8];
    for (uint c = 0, k = first[i]; c < 8; ++c) {
        const int present = (mask >> c) & 1;
        const uint id = present ? children[k] : 0u;
        high[c] = present ? (id + 1u) << 3 : 0u;
        child_group[c] = present ? groups_below[id] : 0;
        t[c] = present ? transforms[k] : 0;
        k += present;
    }
    // The candidates: the mirrors giving the smallest mirrored mask, ascending.
    uint smallest = 256u;
    for (uint m = 0; m < 8; ++m) {
        smallest = min(smallest, mirror_slots(mask, m));
    }
    uint own[8], best[8], key[8];
    int first_m = -1, best_m = 0;
    uint invariant = 1u;
    for (uint m = 0; m < 8; ++m) {
        if (mirror_slots(mask, m) != smallest) {
            continue;
        }
        mirrored_keys(high, child_group, t, m, key);
        if (first_m < 0) {
            first_m = (int)m;
            best_m = (int)m;
            for (int c = 0; c < 8; ++c) {
                own[c] = best[c] = key[c];
            }
            continue;
        }
        int same = 1;
        for (int c = 0; c < 8; ++c) {
            same &= key[c] == own[c];
        }
        invariant |= (uint)same << (m ^ (uint)first_m);
        if (keys_less(key, best)) {
            best_m = (int)m;
            for (int c = 0; c < 8; ++c) {
                best[c] = key[c];
            }
        }
    }
    for (int c = 0; c < 8; ++c) {
        keys[8 * i + c] = best[c];
    }
    mirror[i] = (uchar)best_m;
    group[i] = (uchar)invariant;
}
