// The 8 mirrors of the cube (m = mx | my << 1 | mz << 2 flips the axes of its bits) on
// the sets of a node's child slots and on a 4x4x4 leaf's 64 bits (docs/format.md,
// "Mirrors"; client/svdag/symmetric.py holds the numpy versions).

// The 8-bit set `bits` of child slots with each bit s moved to s ^ m.
static inline uint mirror_slots(uint bits, const int m) {
    if (m & 1) {
        bits = ((bits & 0x55u) << 1) | ((bits >> 1) & 0x55u);
    }
    if (m & 2) {
        bits = ((bits & 0x33u) << 2) | ((bits >> 2) & 0x33u);
    }
    if (m & 4) {
        bits = ((bits & 0x0fu) << 4) | ((bits >> 4) & 0x0fu);
    }
    return bits;
}

// A leaf's 64 bits seen through mirror m: bit x + 4 y + 16 z moves to x' + 4 y' + 16 z',
// x' = 3 - x where m flips x (each 4-bit row reversed: pairs of bits, then pairs of
// pairs), likewise y (the rows of each 16-bit plane) and z (the planes).
static inline ulong mirror_leaf(ulong v, const int m) {
    if (m & 1) {
        v = ((v & 0x5555555555555555ul) << 1) | ((v >> 1) & 0x5555555555555555ul);
        v = ((v & 0x3333333333333333ul) << 2) | ((v >> 2) & 0x3333333333333333ul);
    }
    if (m & 2) {
        v = ((v & 0x0f0f0f0f0f0f0f0ful) << 4) | ((v >> 4) & 0x0f0f0f0f0f0f0f0ful);
        v = ((v & 0x00ff00ff00ff00fful) << 8) | ((v >> 8) & 0x00ff00ff00ff00fful);
    }
    if (m & 4) {
        v = ((v & 0x0000ffff0000fffful) << 16) | ((v >> 16) & 0x0000ffff0000fffful);
        v = (v << 32) | (v >> 32);
    }
    return v;
}
