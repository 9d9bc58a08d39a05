// Hole filling kernels: PLUS's STICK and the gradient-aware fill, one work-item per voxel.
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

inline int inside(int x, int y, int z, int nx, int ny, int nz) {
    return x >= 0 && x < nx && y >= 0 && y < ny && z >= 0 && z < nz;
}

// STICK (PLUS semantics, see holefill.py). out must be a separate buffer; filled[] = 1 where a hole was set.
__kernel void stick(__global const VAL_T* vol, __global const uchar* known, __global VAL_T* out,
                    __global uchar* filled, const int nx, const int ny, const int nz, const int limit,
                    const int n_sticks, const int integer_values, const double vmin, const double vmax) {
    int x = get_global_id(0), y = get_global_id(1), z = get_global_id(2);
    long i = ((long)z * ny + y) * nx + x;
    filled[i] = 0;
    if (known[i]) { out[i] = vol[i]; return; }
    double vals[13], scores[13];
    for (int s = 0; s < 13; ++s) {
        int dx = STICKS[3 * s], dy = STICKS[3 * s + 1], dz = STICKS[3 * s + 2];
        int fwd = 0, rvs = 0;
        double fval = 0.0, rval = 0.0;
        for (int j = 1; j + 1 <= limit; ++j) {
            int xx = x + j * dx, yy = y + j * dy, zz = z + j * dz;
            if (!inside(xx, yy, zz, nx, ny, nz)) break;
            long k = ((long)zz * ny + yy) * nx + xx;
            if (known[k]) { fwd = j; fval = (double)vol[k]; break; }
        }
        scores[s] = 0.0;
        vals[s] = 0.0;
        if (!fwd) continue;
        for (int j = 1; j + fwd + 1 <= limit; ++j) {
            int xx = x - j * dx, yy = y - j * dy, zz = z - j * dz;
            if (!inside(xx, yy, zz, nx, ny, nz)) break;
            long k = ((long)zz * ny + yy) * nx + xx;
            if (known[k]) { rvs = j; rval = (double)vol[k]; break; }
        }
        if (!rvs) continue;
        double total = (double)(fwd + rvs + 1);
        double w_fwd = (double)(rvs + 1) / total;
        double w_rvs = 1.0 - w_fwd;
        double v = w_rvs * rval + w_fwd * fval;
        vals[s] = integer_values ? trunc(v) : v;
        scores[s] = 1.0 / (total * sqrt((double)(dx * dx + dy * dy + dz * dz)));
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
    if (sum_w > 0.0) {
        double r = sum_wv / sum_w;
        if (integer_values) r = trunc(r);
        out[i] = (VAL_T)clamp(r, vmin, vmax);
        filled[i] = 1;
    } else {
        out[i] = (VAL_T)0;
    }
}

// Mean of the known values in the 3x3x3 box around each voxel (0 and cnt 0 where none).
__kernel void box_mean(__global const float* val, __global const uchar* known, __global float* mean,
                       __global uchar* has_mean, const int nx, const int ny, const int nz) {
    int x = get_global_id(0), y = get_global_id(1), z = get_global_id(2);
    long i = ((long)z * ny + y) * nx + x;
    float s = 0.0f;
    int c = 0;
    for (int dz = -1; dz <= 1; ++dz)
        for (int dy = -1; dy <= 1; ++dy)
            for (int dx = -1; dx <= 1; ++dx) {
                int xx = x + dx, yy = y + dy, zz = z + dz;
                if (!inside(xx, yy, zz, nx, ny, nz)) continue;
                long k = ((long)zz * ny + yy) * nx + xx;
                if (known[k]) { s += val[k]; c += 1; }
            }
    mean[i] = c ? s / (float)c : 0.0f;
    has_mean[i] = c > 0;
}

// Unit gradient (3 floats) and edge strength of the box mean, by central differences where both sides exist.
__kernel void gradient(__global const float* mean, __global const uchar* has_mean, __global float* grad,
                       const int nx, const int ny, const int nz, const float edge_scale) {
    int x = get_global_id(0), y = get_global_id(1), z = get_global_id(2);
    long i = ((long)z * ny + y) * nx + x;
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
    grad[4 * i] = g[0] * inv;
    grad[4 * i + 1] = g[1] * inv;
    grad[4 * i + 2] = g[2] * inv;
    grad[4 * i + 3] = fmin(norm / edge_scale, 1.0f);
}

// One fast-marching layer: every hole with a known (or earlier filled) 26-neighbour takes the weighted mean
// of those neighbours, weights exp(-k s (g.d)^2 / |d|^2) / |d|^2. Reads have_in/val_in, writes *_out.
__kernel void gradient_layer(__global const float* val_in, __global const uchar* have_in,
                             __global float* val_out, __global uchar* have_out, __global const float* grad,
                             const int nx, const int ny, const int nz, const float anisotropy,
                             __global uint* changed) {
    int x = get_global_id(0), y = get_global_id(1), z = get_global_id(2);
    long i = ((long)z * ny + y) * nx + x;
    val_out[i] = val_in[i];
    have_out[i] = have_in[i];
    if (have_in[i]) return;
    float gx = grad[4 * i], gy = grad[4 * i + 1], gz = grad[4 * i + 2], st = grad[4 * i + 3];
    float sw = 0.0f, sv = 0.0f;
    for (int dz = -1; dz <= 1; ++dz)
        for (int dy = -1; dy <= 1; ++dy)
            for (int dx = -1; dx <= 1; ++dx) {
                if (!dx && !dy && !dz) continue;
                int xx = x + dx, yy = y + dy, zz = z + dz;
                if (!inside(xx, yy, zz, nx, ny, nz)) continue;
                long k = ((long)zz * ny + yy) * nx + xx;
                if (!have_in[k]) continue;
                float d2 = (float)(dx * dx + dy * dy + dz * dz);
                float along = gz * dz + gy * dy + gx * dx;
                float w = exp(-anisotropy * st * along * along / d2) / d2;
                sw += w;
                sv += w * val_in[k];
            }
    if (sw > 0.0f) {
        val_out[i] = sv / sw;
        have_out[i] = 2;  // filled in this layer
        if (!*changed) atomic_or(changed, 1u);
    }
}
