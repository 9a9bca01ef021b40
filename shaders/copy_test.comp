#version 450
// Infrastructure check: reads one channel of the uploaded volume and writes
// `value * scale` into an R32F storage image. Tests use it to prove that
// upload -> dispatch -> readback is exact and validation-clean.
#include "common.glsl"

// 8x8x2 = 128 invocations: the Vulkan-guaranteed minimum of
// maxComputeWorkGroupInvocations, so it runs on every device.
layout(local_size_x = 8, local_size_y = 8, local_size_z = 2) in;

layout(set = 0, binding = 0) uniform sampler3D u_volume;
layout(set = 0, binding = 1, r32f) uniform writeonly image3D u_out;

// Mirrored by gpu::gpu_data::CopyParams (size and offsets checked by a test).
layout(push_constant) uniform CopyParams {
    ivec3 dims;   // volume size in voxels
    float scale;  // multiplier applied to the fetched value
    int channel;  // which component of the texel to read (0..3)
} pc;

void main() {
    ivec3 voxel = ivec3(gl_GlobalInvocationID);
    if (!inside_volume(voxel, pc.dims)) {
        return;
    }
    vec4 texel = texelFetch(u_volume, voxel, 0);
    imageStore(u_out, voxel, vec4(texel[clamp(pc.channel, 0, 3)] * pc.scale));
}
