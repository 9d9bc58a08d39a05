// Hole filling kernels: PLUS's STICK and the gradient-aware fill, one work-item per listed voxel (the band
// of holes within reach of known data; the host lists them, see holefill_opencl.py).
// numpy references: mlrecon/compound/holefill.py (stick_fill, gradient_aware_fill).
//
// Volumes are (nz, ny, nx) C order, flat index (z * ny + y) * nx + x. "known" = accumulation != 0.
// Build options: -DVAL_T=uchar|ushort|float

#pragma OPENCL EXTENSION cl_khr_fp64 : enable
#pragma OPENCL FP_CONTRACT OFF

#ifndef VAL_T
#define VAL_T uchar
#endif

__constant int STICKS[39] = {1, 0, 0, 0, 1, 0, 0, 0, 1, 1, 1, 0, 1, 0, 1, 0, 1, 1, 1, -1, 0, 1, 0, -1, 0, 1, -1,
                             1, 1, 1, -1, 1, 1, 1, -1, 1, -1, -1, 1};

// Voxel coordinates of a listed flat index (32-bit: volumes have fewer than 2^32 voxels).
#define DECODE(i) \
    uint t_ = (uint)(i) / (uint)nx; \
    int x = (int)((uint)(i) - t_ * (uint)nx), y = (int)(t_ % (uint)ny), z = (int)(t_ / (uint)ny);

inline int inside(int x, int y, int z, int nx, int ny, int nz) {
    return x >= 0 && x < nx && y >= 0 && y < ny && z >= 0 && z < nz;
}

// STICK (PLUS semantics, see holefill.py) at voxel (x, y, z); returns 1 and sets *res where a stick fits.
// score[3 * total + |d|^2 - 1] = 1 / (total * sqrt(|d|^2)), computed on the host in double (same IEEE
// operations as the numpy reference, so the scores and the choice of sticks are bit-identical).
inline int stick_at(__global const VAL_T* vol, __global const uchar* known, __global const double* score,
                    int x, int y, int z, const int nx, const int ny, const int nz, const int limit,
                    const int n_sticks, const int integer_values, double* res) {
    const long plane = (long)nx * ny;
    const long i0 = (long)z * plane + (long)y * nx + x;
    double vals[13], scores[13];
    for (int s = 0; s < 13; ++s) {
        int dx = STICKS[3 * s], dy = STICKS[3 * s + 1], dz = STICKS[3 * s + 2];
        int fwd = 0, rvs = 0;
        double fval = 0.0, rval = 0.0;
        for (int j = 1; j + 1 <= limit; ++j) {
            int xx = x + j * dx, yy = y + j * dy, zz = z + j * dz;
            if (!inside(xx, yy, zz, nx, ny, nz)) break;
            long k = i0 + j * (dz * plane + dy * nx + dx);
            if (known[k]) { fwd = j; fval = (double)vol[k]; break; }
        }
        scores[s] = 0.0;
        vals[s] = 0.0;
        if (!fwd) continue;
        for (int j = 1; j + fwd + 1 <= limit; ++j) {
            int xx = x - j * dx, yy = y - j * dy, zz = z - j * dz;
            if (!inside(xx, yy, zz, nx, ny, nz)) break;
            long k = i0 - j * (dz * plane + dy * nx + dx);
            if (known[k]) { rvs = j; rval = (double)vol[k]; break; }
        }
        if (!rvs) continue;
        double total = (double)(fwd + rvs + 1);
        double w_fwd = (double)(rvs + 1) / total;
        double w_rvs = 1.0 - w_fwd;
        double v = w_rvs * rval + w_fwd * fval;
        vals[s] = integer_values ? trunc(v) : v;
        scores[s] = score[3 * (fwd + rvs + 1) + dx * dx + dy * dy + dz * dz - 1];
    }
    double sum_wv = 0.0, sum_w = 0.0;
    int used = 0;
    for (int round = 0; round < 13 && used < n_sticks; ++round) {
        double best = 0.0;
        for (int s = 0; s < 13; ++s) best = fmax(best, scores[s]);
        if (best <= 0.0) break;
        for (int s = 0; s < 13; ++s) {
            if (scores[s] == best) {
                sum_wv += vals[s] * scores[s];
                sum_w += scores[s];
                used += 1;
                scores[s] = 0.0;
            }
        }
    }
    if (sum_w <= 0.0) return 0;
    double r = sum_wv / sum_w;
    *res = integer_values ? trunc(r) : r;
    return 1;
}

// STICK over a list of hole voxels (flat indices idx[j]): value[j], filled[j] = 1 where a stick fits.
__kernel void stick(__global const VAL_T* vol, __global const uchar* known, __global const uint* idx,
                    __global const double* score, __global VAL_T* value, __global uchar* filled, const int nx, const int ny, const int nz,
                    const int limit, const int n_sticks, const int integer_values, const double vmin,
                    const double vmax) {
    size_t j = get_global_id(0);
    uint i = idx[j];
    DECODE(i)
    double r = 0.0;
    int ok = stick_at(vol, known, score, x, y, z, nx, ny, nz, limit, n_sticks, integer_values, &r);
    value[j] = ok ? (VAL_T)clamp(r, vmin, vmax) : (VAL_T)0;
    filled[j] = (uchar)ok;
}

// The volume as float into both buffers of a layer pair (the gradient-aware fill works in float).
__kernel void to_float(__global const VAL_T* vol, __global float* a, __global float* b) {
    size_t i = get_global_id(0);
    float v = (float)vol[i];
    a[i] = v;
    b[i] = v;
}

// Mean of the known values in the 3x3x3 box around each voxel (0 and has_mean 0 where none), as three
// separable passes over the whole grid (box_x, box_y, box_z; one work-item per voxel, 3D ids x, y, z).
// Sums of integer values stay exact in float (at most 27 * 65535 < 2^24), so the means are those of a
// direct 27-voxel sum.
__kernel void box_x(__global const float* val, __global const uchar* known, __global float* s_out,
                    __global uchar* c_out, const int nx, const int ny, const int nz) {
    int x = get_global_id(0), y = get_global_id(1), z = get_global_id(2);
    long i = ((long)z * ny + y) * nx + x;
    float s = 0.0f;
    uint c = 0;
    for (int d = -1; d <= 1; ++d) {
        int xx = x + d;
        if (xx < 0 || xx >= nx) continue;
        uchar k = known[i + d];
        s += k ? val[i + d] : 0.0f;
        c += k ? 1u : 0u;
    }
    s_out[i] = s;
    c_out[i] = (uchar)c;
}

// One separable pass along y (stride nx) or z (stride nx ny): sums of the three neighbours' partial sums.
// With finish = 1 the result is the mean and the has-mean flag.
__kernel void box_pass(__global const float* s_in, __global const uchar* c_in, __global float* s_out,
                       __global uchar* c_out, const int nx, const int ny, const int nz, const int axis,
                       const int finish) {
    int x = get_global_id(0), y = get_global_id(1), z = get_global_id(2);
    long i = ((long)z * ny + y) * nx + x;
    int coord = axis == 1 ? y : z, n = axis == 1 ? ny : nz;
    long stride = axis == 1 ? (long)nx : (long)nx * ny;
    float s = 0.0f;
    uint c = 0;
    for (int d = -1; d <= 1; ++d) {
        int cc = coord + d;
        if (cc < 0 || cc >= n) continue;
        s += s_in[i + d * stride];
        c += c_in[i + d * stride];
    }
    if (finish) {
        s_out[i] = c ? s / (float)c : 0.0f;
        c_out[i] = c > 0;
    } else {
        s_out[i] = s;
        c_out[i] = (uchar)c;
    }
}

// Unit gradient (3 floats) and edge strength of the box mean, by central differences where both sides exist,
// at the listed voxels: grad[4 j ..] for voxel idx[j].
__kernel void gradient(__global const float* mean, __global const uchar* has_mean, __global const uint* idx,
                       __global float* grad, const int nx, const int ny, const int nz, const float edge_scale) {
    size_t j = get_global_id(0);
    long i = idx[j];
    DECODE(i)
    float g[3];
    int c[3] = {x, y, z};
    int n[3] = {nx, ny, nz};
    long stride[3] = {1, nx, (long)nx * ny};
    for (int a = 0; a < 3; ++a) {
        g[a] = 0.0f;
        if (c[a] > 0 && c[a] < n[a] - 1 && has_mean[i - stride[a]] && has_mean[i + stride[a]])
            g[a] = 0.5f * (mean[i + stride[a]] - mean[i - stride[a]]);
    }
    float norm = sqrt(g[0] * g[0] + g[1] * g[1] + g[2] * g[2]);
    float inv = norm > 0.0f ? 1.0f / norm : 0.0f;
    grad[4 * j] = g[0] * inv;
    grad[4 * j + 1] = g[1] * inv;
    grad[4 * j + 2] = g[2] * inv;
    grad[4 * j + 3] = fmin(norm / edge_scale, 1.0f);
}

// One fast-marching layer: every hole with a known (or earlier filled) 26-neighbour takes the weighted mean
// of those neighbours, weights exp(-k s (g.d)^2 / |d|^2) / |d|^2. Reads have_in/val_in, writes *_out, at
// the listed holes idx[j] only (every hole that can be reached within the layer limit; the other voxels
// never change, and both buffer pairs hold them).
__kernel void gradient_layer(__global const float* val_in, __global const uchar* have_in,
                             __global float* val_out, __global uchar* have_out, __global const uint* idx,
                             __global const float* grad, const int nx, const int ny, const int nz,
                             const float anisotropy, __global uint* changed) {
    size_t j = get_global_id(0);
    long i = idx[j];
    DECODE(i)
    val_out[i] = val_in[i];
    have_out[i] = have_in[i];
    if (have_in[i]) return;
    float gx = grad[4 * j], gy = grad[4 * j + 1], gz = grad[4 * j + 2], st = grad[4 * j + 3];
    // The weight of offset -d equals that of d bit for bit (IEEE negation is exact and rounding symmetric),
    // so one exp serves both; the sums then run in the reference's neighbour order.
    float w[27];
    long k_of[27];
    for (int n = 0; n < 13; ++n) {
        int dx = n % 3 - 1, dy = (n / 3) % 3 - 1, dz = n / 9 - 1;
        int a = inside(x + dx, y + dy, z + dz, nx, ny, nz), b = inside(x - dx, y - dy, z - dz, nx, ny, nz);
        long ka = i + ((long)dz * ny + dy) * nx + dx, kb = i - (((long)dz * ny + dy) * nx + dx);
        a = a && have_in[ka];
        b = b && have_in[kb];
        k_of[n] = ka;
        k_of[26 - n] = kb;
        float e = 0.0f;
        if (a || b) {
            float d2 = (float)(dx * dx + dy * dy + dz * dz);
            float along = gz * dz + gy * dy + gx * dx;
            e = exp(-anisotropy * st * along * along / d2) / d2;
        }
        w[n] = a ? e : -1.0f;
        w[26 - n] = b ? e : -1.0f;
    }
    float sw = 0.0f, sv = 0.0f;
    for (int n = 0; n < 27; ++n) {
        if (n == 13 || w[n] < 0.0f) continue;
        sw += w[n];
        sv += w[n] * val_in[k_of[n]];
    }
    if (sw > 0.0f) {
        val_out[i] = sv / sw;
        have_out[i] = 2;  // filled in this layer
        if (!*changed) atomic_or(changed, 1u);
    }
}

// Compact read-back: value[j], have[j] of the listed voxels idx[j].
__kernel void gather(__global const float* val, __global const uchar* have, __global const uint* idx,
                     __global float* val_c, __global uchar* have_c) {
    size_t j = get_global_id(0);
    long i = idx[j];
    val_c[j] = val[i];
    have_c[j] = have[i];
}
