#version 450
// Shading normals for the PRE ray caster: per voxel, the central-difference
// gradient of the data (luminance for RGB, clamp-to-edge, real spacing),
// normalised and stored as 0.5 + 0.5 n in RGBA8 (zero where the data is
// flat). Sampled trilinearly, it replaces six neighbour fetches per ray
// sample with one. See gpu::raycast::NormalsParams.
#include "common.glsl"

layout(local_size_x = 8, local_size_y = 8, local_size_z = 4) in;

layout(set = 0, binding = 0) uniform sampler3D u_volume;
layout(set = 0, binding = 1, rgba8) writeonly uniform image3D u_normals;

// Mirrored by gpu::raycast::NormalsParams.
layout(push_constant) uniform NormalsParams {
    ivec4 dims;            // xyz: volume voxels
    vec4 half_inv_spacing; // xyz: 0.5 / spacing_mm
    vec4 luminance;        // xyz: channel weights
} pc;

float lum(ivec3 p) {
    return dot(texelFetch(u_volume, p, 0).xyz, pc.luminance.xyz);
}

void main() {
    ivec3 v = ivec3(gl_GlobalInvocationID);
    if (!inside_volume(v, pc.dims.xyz)) {
        return;
    }
    ivec3 last = pc.dims.xyz - 1;
    vec3 g = vec3(lum(ivec3(min(v.x + 1, last.x), v.y, v.z)) - lum(ivec3(max(v.x - 1, 0), v.y, v.z)),
                  lum(ivec3(v.x, min(v.y + 1, last.y), v.z)) - lum(ivec3(v.x, max(v.y - 1, 0), v.z)),
                  lum(ivec3(v.x, v.y, min(v.z + 1, last.z))) - lum(ivec3(v.x, v.y, max(v.z - 1, 0))))
             * pc.half_inv_spacing.xyz;
    float len = length(g);
    vec3 n = len > 1e-6 ? g / len : vec3(0.0);
    imageStore(u_normals, v, vec4(0.5 + 0.5 * n, 1.0));
}
