// Body of the three classify_mlp_*.comp shaders: one invocation per voxel,
// features -> MLP -> certainty image. The includer defines exactly one of
// WEIGHTS_PUSH, WEIGHTS_UNIFORM, WEIGHTS_STORAGE.
#include "features.glsl"

layout(local_size_x_id = 6, local_size_y_id = 7, local_size_z_id = 8) in;

// R16_UNORM or R32_SFLOAT: written without a format qualifier
// (shaderStorageImageWriteWithoutFormat), so one shader serves both.
layout(set = 0, binding = 1) writeonly uniform image3D u_certainty;

#if defined(WEIGHTS_PUSH)
// Mirrored by gpu::gpu_data::MlpPushWeights. 128 bytes: the Vulkan-guaranteed
// maxPushConstantsSize, so the variant exists on every device.
layout(push_constant) uniform MlpPushWeights {
    float w[32];
} pc;
float mlp_weight(int i) { return pc.w[i]; }
#elif defined(WEIGHTS_UNIFORM)
// Mirrored by gpu::gpu_data::MLP_UNIFORM_VEC4S. 16 KiB: the guaranteed
// maxUniformBufferRange; std140 arrays of float would stride 16, so vec4.
layout(std140, set = 0, binding = 3) uniform MlpUniformWeights {
    vec4 w[1024];
} u_weights;
float mlp_weight(int i) { return u_weights.w[i >> 2][i & 3]; }
#elif defined(WEIGHTS_STORAGE)
layout(std430, set = 0, binding = 3) readonly restrict buffer MlpStorageWeights {
    float w[];
} s_weights;
float mlp_weight(int i) { return s_weights.w[i]; }
#else
#error "define WEIGHTS_PUSH, WEIGHTS_UNIFORM or WEIGHTS_STORAGE"
#endif

#include "mlp.glsl"

void main() {
    ivec3 voxel = ivec3(gl_GlobalInvocationID);
    if (!inside_volume(voxel, u_features.dims.xyz)) {
        return;
    }
    float feat[MAX_FEATURES];
    extract_features(voxel, feat);
    imageStore(u_certainty, voxel, vec4(mlp_forward(feat)));
}
