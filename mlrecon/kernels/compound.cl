// Compounding kernels: paste posed B-mode frames into a voxel grid (bin filling / trilinear splat).
//
// Geometry is exact integer arithmetic: each frame's pixel-to-voxel-index matrix comes as 32.32 fixed point
// (long), columns u-step, v-step, offset (+1/2 already added), rows x, y, z; pos >> 32 is the nearest voxel.
// The numpy reference (mlrecon/compound/hits.py) does the same integer operations, so nearest-voxel hits are
// identical. Accumulation is order independent: integer atomics for nearest voxel (exact), float
// compare-and-swap adds for the trilinear mean (within float rounding of the reference), atomic_max on
// order stamps for LATEST (the last hit in paste order wins, as in the reference).
//
// Work decomposition: get_global_id(0) = segment, a run of at most CHUNK consecutive pasted pixels of one
// image row (segs[4*s..]: row v, first column u0, length, paste ordinal of its first pixel), get_global_id(1)
// = frame within the batch. Positions advance by the u step along the run (exact integer arithmetic, no
// division). Consecutive pixels of a row mostly land in the same voxel, so nearest-voxel kernels merge runs
// locally and issue one atomic per run.
//
// Build options: -DPIXEL_T=uchar|ushort -DCHUNK=n

#pragma OPENCL EXTENSION cl_khr_int64_base_atomics : enable
#pragma OPENCL FP_CONTRACT OFF

#ifndef PIXEL_T
#define PIXEL_T uchar
#endif
#ifndef CHUNK
#define CHUNK 32
#endif

// Segment c: row v, columns u0 .. u0 + len - 1, paste ordinals k0 .. k1 - 1; row = flat index of (0, v) + u0.
#define SEGMENT_SETUP \
    int v = segs[4 * c], u0 = segs[4 * c + 1], k0 = segs[4 * c + 3], k1 = k0 + segs[4 * c + 2]; \
    int row = v * width + u0;

// Fixed-point position of the segment's first pixel, then step along u (exact: integer adds).
#define NN_START \
    __global const long* m = mats + 9 * f; \
    long px = m[0] * u0 + m[1] * v + m[2], py = m[3] * u0 + m[4] * v + m[5], pz = m[6] * u0 + m[7] * v + m[8]; \
    const long sx = m[0], sy = m[3], sz = m[6];
#define NN_VOXEL(vox) \
    long vox; { long ix = px >> FIXED_SHIFT, iy = py >> FIXED_SHIFT, iz = pz >> FIXED_SHIFT; \
      vox = (ix < 0 || ix >= nx || iy < 0 || iy >= ny || iz < 0 || iz >= nz) ? -1 : (iz * ny + iy) * (long)nx + ix; } \
    px += sx; py += sy; pz += sz;

#define FIXED_SHIFT 32
#define HALF_FIXED ((long)1 << 31)
#define FRAC_MASK (((long)1 << 32) - 1)

// Steps n in [1, rem] from fixed-point position p (step s) until the voxel index p >> 32 changes; rem if it
// does not change within the rem - 1 remaining pixels. Exact integer arithmetic (no rounding): the run ends
// where the per-pixel walk would see the first different index.
inline int steps_to_change(long p, long s, int rem) {
    long last = p + (long)(rem - 1) * s;
    long b, d;
    if (s > 0) {
        b = ((p >> FIXED_SHIFT) + 1) << FIXED_SHIFT;  // first position of the next index
        if (last < b) return rem;
        d = b - p;  // need n s >= d, 1 <= d <= 2^32
    } else if (s < 0) {
        b = (p >> FIXED_SHIFT) << FIXED_SHIFT;  // first position of this index
        if (last >= b) return rem;
        s = -s;
        d = p - b + 1;  // need n s >= d, i.e. p - n |s| < b
    } else {
        return rem;
    }
    return (int)((d + s - 1) / s);  // ceil(d / s)
}

// Walk a segment as runs of pixels that share one voxel (the run boundaries computed, not found pixel by
// pixel); the body (macro arguments) sees the run [q0, q1) of the segment and its voxel vox (-1: outside the grid).
#define RUN_WALK(...) \
    __global const long* m = mats + 9 * f; \
    long px = m[0] * u0 + m[1] * v + m[2], py = m[3] * u0 + m[4] * v + m[5], pz = m[6] * u0 + m[7] * v + m[8]; \
    const long sx = m[0], sy = m[3], sz = m[6]; \
    const int len = k1 - k0; \
    for (int q0 = 0; q0 < len;) { \
        int rem = len - q0; \
        int n = min(steps_to_change(px, sx, rem), min(steps_to_change(py, sy, rem), steps_to_change(pz, sz, rem))); \
        int q1 = q0 + n; \
        long ix = px >> FIXED_SHIFT, iy = py >> FIXED_SHIFT, iz = pz >> FIXED_SHIFT; \
        long vox = (ix < 0 || ix >= nx || iy < 0 || iy >= ny || iz < 0 || iz >= nz) ? -1 : (iz * ny + iy) * (long)nx + ix; \
        __VA_ARGS__ \
        px += n * sx; py += n * sy; pz += n * sz; \
        q0 = q1; \
    }

// Nearest voxel, MEAN: integer sums and counts (exact, order independent), one atomic pair per run.
__kernel void nn_mean(__global const PIXEL_T* frames, __global const int* segs, const int n_pix,
                      const int width, const int frame_stride, __global const long* mats,
                      const int nx, const int ny, const int nz,
                      __global uint* sum, __global uint* count, const uint reject_below) {
    int c = get_global_id(0), f = get_global_id(1);
    SEGMENT_SETUP
    __global const PIXEL_T* fr = frames + (long)f * frame_stride + row;
    RUN_WALK(
        if (vox >= 0) {
            uint acc_s = 0, acc_n = 0;
            for (int q = q0; q < q1; ++q) {
                uint val = (uint)fr[q];
                uint ok = val >= reject_below;
                acc_s += ok ? val : 0u;
                acc_n += ok;
            }
            if (acc_n) { atomic_add(sum + vox, acc_s); atomic_add(count + vox, acc_n); }
        }
    )
}

// Nearest voxel, MAXIMUM: atomic_max of values (exact), hit counts, one atomic pair per run.
__kernel void nn_max(__global const PIXEL_T* frames, __global const int* segs, const int n_pix,
                     const int width, const int frame_stride, __global const long* mats,
                     const int nx, const int ny, const int nz,
                     __global uint* value, __global uint* count, const uint reject_below) {
    int c = get_global_id(0), f = get_global_id(1);
    SEGMENT_SETUP
    __global const PIXEL_T* fr = frames + (long)f * frame_stride + row;
    RUN_WALK(
        if (vox >= 0) {
            uint acc_m = 0, acc_n = 0;
            for (int q = q0; q < q1; ++q) {
                uint val = (uint)fr[q];
                uint ok = val >= reject_below;
                acc_m = ok ? max(acc_m, val) : acc_m;
                acc_n += ok;
            }
            if (acc_n) { atomic_max(value + vox, acc_m); atomic_add(count + vox, acc_n); }
        }
    )
}

// Nearest voxel, LATEST, pass 1: stamp each voxel with the largest paste-order key that hits it.
__kernel void nn_latest_stamp(__global const PIXEL_T* frames, __global const int* segs, const int n_pix,
                              const int width, const int frame_stride, __global const long* mats,
                              const int nx, const int ny, const int nz,
                              __global uint* stamp, __global uint* count, const uint reject_below,
                              const uint base) {
    int c = get_global_id(0), f = get_global_id(1);
    SEGMENT_SETUP
    NN_START
    __global const PIXEL_T* fr = frames + (long)f * frame_stride;
    long cur = -1;
    uint key_max = 0, acc_n = 0;
    for (int k = k0; k < k1; ++k) {
        int p = row + k - k0;
        if ((uint)fr[p] < reject_below) { px += sx; py += sy; pz += sz; continue; }
        NN_VOXEL(vox)
        if (vox != cur) {
            if (cur >= 0) { atomic_max(stamp + cur, key_max); atomic_add(count + cur, acc_n); }
            cur = vox; key_max = 0; acc_n = 0;
        }
        if (vox >= 0) { key_max = base + (uint)(f * n_pix + k); acc_n += 1; }
    }
    if (cur >= 0) { atomic_max(stamp + cur, key_max); atomic_add(count + cur, acc_n); }
}

// Nearest voxel, LATEST, pass 2: the hit whose key won writes its value.
__kernel void nn_latest_write(__global const PIXEL_T* frames, __global const int* segs, const int n_pix,
                              const int width, const int frame_stride, __global const long* mats,
                              const int nx, const int ny, const int nz,
                              __global const uint* stamp, __global uint* value, const uint reject_below,
                              const uint base) {
    int c = get_global_id(0), f = get_global_id(1);
    SEGMENT_SETUP
    NN_START
    __global const PIXEL_T* fr = frames + (long)f * frame_stride;
    for (int k = k0; k < k1; ++k) {
        int p = row + k - k0;
        uint val = (uint)fr[p];
        if (val < reject_below) { px += sx; py += sy; pz += sz; continue; }
        NN_VOXEL(vox)
        if (vox >= 0 && stamp[vox] == base + (uint)(f * n_pix + k)) value[vox] = val;
    }
}

inline void atomic_add_float(volatile __global float* addr, float x) {
    union { uint u; float f; } old, upd;
    do {
        old.f = *addr;
        upd.f = old.f + x;
    } while (atomic_cmpxchg((volatile __global uint*)addr, old.u, upd.u) != old.u);
}

// Trilinear cell of pixel (u, v): base voxel, fractions, and whether the whole 2x2x2 cell is inside.
inline int lin_cell(__global const long* mats, int f, int u, int v, int nx, int ny, int nz,
                    long* b, long* fr) {
    __global const long* m = mats + 9 * f;
    long inside = 1;
    for (int a = 0; a < 3; ++a) {
        long pos = m[3 * a] * u + m[3 * a + 1] * v + m[3 * a + 2] - HALF_FIXED;
        long base = pos >> FIXED_SHIFT;
        long frac = pos & FRAC_MASK;
        long upper = base + (frac != 0);
        long n = a == 0 ? nx : (a == 1 ? ny : nz);
        if (base < 0 || upper >= n) inside = 0;
        b[a] = base;
        fr[a] = frac;
    }
    return (int)inside;
}

// Trilinear weight of corner j (bit 2 = x, bit 1 = y, bit 0 = z) from the raw 32-bit fractions. plus_fixed:
// PLUS's 18.14 fixed point (fractions in 1/16384, products (a * b + 8192) >> 14), as hits.linear_hits.
inline double corner_weight(const long* fr, int j, int plus_fixed) {
    int dx = (j >> 2) & 1, dy = (j >> 1) & 1, dz = j & 1;
    if (plus_fixed) {
        long f0 = fr[0] >> 18, f1 = fr[1] >> 18, f2 = fr[2] >> 18;
        long wx = dx ? f0 : 16384 - f0, wy = dy ? f1 : 16384 - f1, wz = dz ? f2 : 16384 - f2;
        long wyz = (wy * wz + 8192) >> 14;
        return (double)((wx * wyz + 8192) >> 14) / 16384.0;
    }
    double g0 = (double)fr[0] / 4294967296.0, g1 = (double)fr[1] / 4294967296.0, g2 = (double)fr[2] / 4294967296.0;
    double wx = dx ? g0 : 1.0 - g0, wy = dy ? g1 : 1.0 - g1, wz = dz ? g2 : 1.0 - g2;
    return wx * (wy * wz);
}

// Trilinear splat. mode 0 = MEAN (weighted sums), 1 = MAXIMUM, 2 = LATEST stamps (corners with w >= 1/8).
__kernel void lin_splat(__global const PIXEL_T* frames, __global const int* segs, const int n_pix,
                        const int width, const int frame_stride, __global const long* mats,
                        const int nx, const int ny, const int nz,
                        __global float* wsum, __global float* vsum, __global uint* value, __global uint* count,
                        const uint reject_below, const int mode, const uint base_key, const int plus_fixed) {
    int c = get_global_id(0), f = get_global_id(1);
    SEGMENT_SETUP
    __global const PIXEL_T* frm = frames + (long)f * frame_stride;
    for (int k = k0; k < k1; ++k) {
        int p = row + k - k0;
        uint val = (uint)frm[p];
        if (val < reject_below) continue;
        long b[3];
        long fr[3];
        if (!lin_cell(mats, f, u0 + k - k0, v, nx, ny, nz, b, fr)) continue;
        for (int j = 7; j >= 0; --j) {
            int dx = (j >> 2) & 1, dy = (j >> 1) & 1, dz = j & 1;
            double w = corner_weight(fr, j, plus_fixed);
            if (w <= 0.0) continue;
            long vox = ((b[2] + dz) * ny + (b[1] + dy)) * (long)nx + (b[0] + dx);
            if (mode == 0) {
                atomic_add_float(wsum + vox, (float)w);
                atomic_add_float(vsum + vox, (float)(w * (double)val));
                atomic_inc(count + vox);
            } else if (w >= 0.125) {
                if (mode == 1) atomic_max(value + vox, val);
                else atomic_max(value + vox, base_key + (uint)((f * n_pix + k) * 8 + (7 - j)));
                atomic_inc(count + vox);
            }
        }
    }
}

// LATEST trilinear, pass 2: write the value of the winning (pixel, corner) key.
__kernel void lin_latest_write(__global const PIXEL_T* frames, __global const int* segs, const int n_pix,
                               const int width, const int frame_stride, __global const long* mats,
                               const int nx, const int ny, const int nz,
                               __global const uint* stamp, __global uint* value,
                               const uint reject_below, const uint base_key, const int plus_fixed) {
    int c = get_global_id(0), f = get_global_id(1);
    SEGMENT_SETUP
    __global const PIXEL_T* frm = frames + (long)f * frame_stride;
    for (int k = k0; k < k1; ++k) {
        int p = row + k - k0;
        uint val = (uint)frm[p];
        if (val < reject_below) continue;
        long b[3];
        long fr[3];
        if (!lin_cell(mats, f, u0 + k - k0, v, nx, ny, nz, b, fr)) continue;
        for (int j = 7; j >= 0; --j) {
            int dx = (j >> 2) & 1, dy = (j >> 1) & 1, dz = j & 1;
            double w = corner_weight(fr, j, plus_fixed);
            if (w < 0.125) continue;
            long vox = ((b[2] + dz) * ny + (b[1] + dy)) * (long)nx + (b[0] + dx);
            if (stamp[vox] == base_key + (uint)((f * n_pix + k) * 8 + (7 - j))) value[vox] = val;
        }
    }
}

// Rebase LATEST stamps before the key counter would wrap: every stamped voxel keeps key 1.
__kernel void rebase_stamps(__global uint* stamp) {
    size_t i = get_global_id(0);
    stamp[i] = stamp[i] ? 1u : 0u;
}

// MEAN finalisation, nearest voxel: round half up of sum / count in integers (exact).
__kernel void finish_nn_mean(__global const uint* sum, __global const uint* count, __global uint* out) {
    size_t i = get_global_id(0);
    ulong c = count[i];
    out[i] = c ? (uint)((2 * (ulong)sum[i] + c) / (2 * c)) : 0u;
}

// MEAN finalisation, trilinear: round half up of vsum / wsum.
__kernel void finish_lin_mean(__global const float* vsum, __global const float* wsum, __global uint* out) {
    size_t i = get_global_id(0);
    float w = wsum[i];
    out[i] = w > 0.0f ? (uint)floor(vsum[i] / w + 0.5f) : 0u;
}
