#version 450
// The feature bank's source plane (gpu::bank): one normalised channel of the
// volume, or the luminance of the normalised channels, into an R32F plane,
// with the same decode and normalisation as the CPU's normalised planes
// (features::extract) and as shaders/lib/features.glsl.
#include "features.glsl"

layout(local_size_x = 8, local_size_y = 8, local_size_z = 4) in;

layout(set = 0, binding = 1, r32f) writeonly uniform image3D u_out;

// Mirrored by gpu::gpu_data::BankPrepareParams.
layout(push_constant) uniform BankPrepareParams {
    int what; // 0..2: that channel; 3: luminance (features::LUMINANCE)
} pc;

void main() {
    ivec3 voxel = ivec3(gl_GlobalInvocationID);
    if (!inside_volume(voxel, u_features.dims.xyz)) {
        return;
    }
    vec4 n = fetch_normalised(voxel);
    precise float v;
    if (pc.what < 3) {
        v = n[pc.what];
    } else {
        precise float r = 0.299 * n.x;
        precise float g = 0.587 * n.y;
        precise float b = 0.114 * n.z;
        v = (r + g) + b;
    }
    imageStore(u_out, voxel, vec4(v));
}
