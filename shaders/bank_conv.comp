#version 450
// One separable pass of the feature bank (gpu::bank): an R32F plane
// convolved along y or z with one kernel of features::filters::Kernel
// (centre tap, then one side: out = c*in[i] + sum_k w_k (in[i+k] +- in[i-k]),
// minus for the antisymmetric first derivative), clamp-to-edge, summed in
// the CPU's order with separate roundings (`precise`), so the result is the
// CPU's bit for bit. A workgroup is 32 columns (x) by TILE outputs along the
// axis; the TILE + 2r source values of each column go through workgroup
// shared memory once, instead of 2r + 1 image loads per output. Radii past
// MAX_APRON (sigma > ~14 voxels), and `tiled = 0` (CPU drivers, where
// barriers are emulated), read the image directly.
#include "common.glsl"

layout(local_size_x = 32, local_size_y = 8, local_size_z = 1) in;

layout(set = 0, binding = 0, r32f) readonly uniform image3D u_src;
layout(set = 0, binding = 1, r32f) writeonly uniform image3D u_dst;
// Every kernel of the bank, each as centre then side taps (gpu::bank::Taps).
layout(std430, set = 0, binding = 2) readonly restrict buffer BankTaps {
    float taps[];
} s_taps;

// Mirrored by gpu::gpu_data::BankConvParams.
layout(push_constant) uniform BankConvParams {
    ivec4 dims;     // xyz: grid voxels; w: axis (1 = y, 2 = z)
    int tap_offset; // index of the kernel's centre tap in s_taps
    int radius;     // side taps
    int antisymmetric;
    int tiled;      // 1: through shared memory (when radius <= MAX_APRON)
} pc;

const int TILE = 8;
const int MAX_APRON = 56;
shared float s_tile[TILE + 2 * MAX_APRON][32];

// The grid point `along` voxels along the axis, at column x and the other
// coordinate `other`, clamped to the grid.
ivec3 at(int x, int along, int other) {
    int n = pc.dims.w == 1 ? pc.dims.y : pc.dims.z;
    int a = clamp(along, 0, n - 1);
    return pc.dims.w == 1 ? ivec3(x, a, other) : ivec3(x, other, a);
}

void main() {
    int lx = int(gl_LocalInvocationID.x);
    int ly = int(gl_LocalInvocationID.y);
    int x = int(gl_WorkGroupID.x) * 32 + lx;
    int base = int(gl_WorkGroupID.y) * TILE;
    int along = base + ly;
    int other = int(gl_WorkGroupID.z);
    int n_along = pc.dims.w == 1 ? pc.dims.y : pc.dims.z;
    int xc = min(x, pc.dims.x - 1);
    int r = pc.radius;
    float centre_w = s_taps.taps[pc.tap_offset];
    precise float o;
    if (pc.tiled != 0 && r <= MAX_APRON) {
        // Uniform branch (push constant): every invocation reaches the barrier.
        for (int i = ly; i < TILE + 2 * r; i += TILE) {
            s_tile[i][lx] = imageLoad(u_src, at(xc, base - r + i, other)).x;
        }
        barrier();
        int c = ly + r;
        o = centre_w * s_tile[c][lx];
        for (int k = 1; k <= r; ++k) {
            float w = s_taps.taps[pc.tap_offset + k];
            precise float pair = pc.antisymmetric != 0 ? s_tile[c + k][lx] - s_tile[c - k][lx]
                                                       : s_tile[c + k][lx] + s_tile[c - k][lx];
            precise float term = w * pair;
            o = o + term;
        }
    } else {
        o = centre_w * imageLoad(u_src, at(xc, along, other)).x;
        for (int k = 1; k <= r; ++k) {
            float w = s_taps.taps[pc.tap_offset + k];
            float p = imageLoad(u_src, at(xc, along + k, other)).x;
            float m = imageLoad(u_src, at(xc, along - k, other)).x;
            precise float pair = pc.antisymmetric != 0 ? p - m : p + m;
            precise float term = w * pair;
            o = o + term;
        }
    }
    if (x < pc.dims.x && along < n_along) {
        imageStore(u_dst, at(x, along, other), vec4(o));
    }
}
