#version 450
// Shading normals for the PRE ray caster: per voxel, the central-difference
// gradient of the normalised data (features::ChannelNorm of the volume's own
// statistics; luminance for RGB, clamp-to-edge, real spacing), normalised and
// stored as 0.5 + 0.5 n in RGBA8 (zero where the data is flat). Sampled
// trilinearly, it replaces six neighbour fetches per ray sample with one.
// Normalising first makes the normals independent of the data's units (raw
// values ~1e-30 gave no normals, ~1e30 overflowed |g|) and of NaN/Inf voxels
// (0 / the clamp limits, as for the classifier). See gpu::raycast::NormalsParams.
#include "common.glsl"

layout(local_size_x = 8, local_size_y = 8, local_size_z = 4) in;

layout(set = 0, binding = 0) uniform sampler3D u_volume;
layout(set = 0, binding = 1, rgba8) writeonly uniform image3D u_normals;

// Mirrored by gpu::raycast::NormalsParams.
layout(push_constant) uniform NormalsParams {
    ivec4 dims;            // xyz: volume voxels
    vec4 half_inv_spacing; // xyz: 0.5 / spacing_mm
    vec4 luminance;        // xyz: channel weights
    vec4 norm_offset;      // per channel
    vec4 norm_scale;       // per channel
    vec4 decode;           // x: raw scale, y: raw offset, z: 1 = round(texel * scale)
} pc;

const float NORM_MIN = -0.5; // features::NORM_MIN
const float NORM_MAX = 1.5;  // features::NORM_MAX

// ChannelNorm::apply of channel c of a texel: NaN -> 0, else clamped.
float normalised(vec4 texel, int c) {
    float raw = texel[c] * pc.decode.x;
    if (pc.decode.z != 0.0) {
        raw = round(raw);
    }
    float t = (raw + pc.decode.y - pc.norm_offset[c]) * pc.norm_scale[c];
    bool nan = (floatBitsToUint(t) & 0x7fffffffu) > 0x7f800000u;
    return nan ? 0.0 : clamp(t, NORM_MIN, NORM_MAX);
}

float lum(ivec3 p) {
    vec4 t = texelFetch(u_volume, p, 0);
    return normalised(t, 0) * pc.luminance.x + normalised(t, 1) * pc.luminance.y
         + normalised(t, 2) * pc.luminance.z;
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
