#version 450
// The POST neighbourhood image (gpu::raycast, PostFetch::Packed): for every
// voxel c of the volume and a one-voxel apron around it (c in [-1, n] per
// axis, stored at c + 1), the integer texels of c and of its six face
// neighbours, each clamped to the volume per axis, packed into one texel:
// 8-bit volumes into RG32UI (bytes: c, -x, +x, -y, +y, -z, +z), 16-bit ones
// into RGBA32UI (halves in the same order). Interpolating the eight texels
// around a ray sample reproduces the seven clamp-to-edge trilinear lookups
// of the volume at the sample and its ±1 voxel neighbours, with 8 texel
// fetches instead of 56. See gpu::raycast::NeighbourhoodParams.
#include "common.glsl"

layout(local_size_x = 8, local_size_y = 8, local_size_z = 4) in;

layout(set = 0, binding = 0) uniform sampler3D u_volume;
// RG32UI or RGBA32UI: written without a format qualifier (one shader for
// both; GpuContext enables shaderStorageImageWriteWithoutFormat).
layout(set = 0, binding = 1) writeonly uniform uimage3D u_packed;

// Mirrored by gpu::raycast::NeighbourhoodParams.
layout(push_constant) uniform NeighbourhoodParams {
    ivec4 dims; // xyz: volume voxels; w: bits per texel (8 or 16)
} pc;

// The stored integer of voxel p, clamped to the volume per axis (UNORM:
// texel * (2^bits - 1) is that integer up to rounding).
uint texel_at(ivec3 p) {
    ivec3 q = clamp(p, ivec3(0), pc.dims.xyz - 1);
    float top = pc.dims.w == 8 ? 255.0 : 65535.0;
    return uint(round(texelFetch(u_volume, q, 0).r * top));
}

void main() {
    ivec3 a = ivec3(gl_GlobalInvocationID);
    if (!inside_volume(a, pc.dims.xyz + 2)) {
        return;
    }
    ivec3 c = a - 1;
    uint v0 = texel_at(c);
    uint v1 = texel_at(c - ivec3(1, 0, 0));
    uint v2 = texel_at(c + ivec3(1, 0, 0));
    uint v3 = texel_at(c - ivec3(0, 1, 0));
    uint v4 = texel_at(c + ivec3(0, 1, 0));
    uint v5 = texel_at(c - ivec3(0, 0, 1));
    uint v6 = texel_at(c + ivec3(0, 0, 1));
    uvec4 packed;
    if (pc.dims.w == 8) {
        packed = uvec4(v0 | (v1 << 8) | (v2 << 16) | (v3 << 24), v4 | (v5 << 8) | (v6 << 16), 0u, 0u);
    } else {
        packed = uvec4(v0 | (v1 << 16), v2 | (v3 << 16), v4 | (v5 << 16), v6);
    }
    imageStore(u_packed, a, packed);
}
