// Where the MLP weights live, shared by classify_mlp_main.glsl and
// raycast_main.glsl: defines `float mlp_raw_weight(int i)` (flat index into
// the weight array) and MLP_WEIGHT_SLOTS, how many weights the block holds.
// The includer defines exactly one of WEIGHTS_PUSH, WEIGHTS_UNIFORM,
// WEIGHTS_STORAGE.
#ifndef VOLPAINT_MLP_WEIGHTS_GLSL
#define VOLPAINT_MLP_WEIGHTS_GLSL

#if defined(WEIGHTS_PUSH)
// Mirrored by gpu::gpu_data::MlpPushWeights. 128 bytes: the Vulkan-guaranteed
// maxPushConstantsSize, so the variant exists on every device.
layout(push_constant) uniform MlpPushWeights {
    float w[32];
} pc;
float mlp_raw_weight(int i) { return pc.w[i]; }
#define MLP_WEIGHT_SLOTS 32
#elif defined(WEIGHTS_UNIFORM)
// Mirrored by gpu::gpu_data::MLP_UNIFORM_VEC4S. 16 KiB: the guaranteed
// maxUniformBufferRange; std140 arrays of float would stride 16, so vec4.
layout(std140, set = 0, binding = BINDING_MODEL) uniform MlpUniformWeights {
    vec4 w[1024];
} u_weights;
float mlp_raw_weight(int i) { return u_weights.w[i >> 2][i & 3]; }
#define MLP_WEIGHT_SLOTS 4096
#elif defined(WEIGHTS_STORAGE)
layout(std430, set = 0, binding = BINDING_MODEL) readonly restrict buffer MlpStorageWeights {
    float w[];
} s_weights;
float mlp_raw_weight(int i) { return s_weights.w[i]; }
// Unbounded; only a bound for literal indices (raycast_main.glsl).
#define MLP_WEIGHT_SLOTS 1000000
#else
#error "define WEIGHTS_PUSH, WEIGHTS_UNIFORM or WEIGHTS_STORAGE"
#endif

#endif
