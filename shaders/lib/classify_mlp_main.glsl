// Body of the three classify_mlp_*.comp shaders: one invocation per voxel,
// features -> MLP -> certainty image. The includer defines exactly one of
// WEIGHTS_PUSH, WEIGHTS_UNIFORM, WEIGHTS_STORAGE.
#include "features.glsl"

layout(local_size_x_id = 6, local_size_y_id = 7, local_size_z_id = 8) in;

// R16_UNORM or R32_SFLOAT: written without a format qualifier
// (shaderStorageImageWriteWithoutFormat), so one shader serves both.
layout(set = 0, binding = BINDING_CLASSIFY_OUTPUT) writeonly uniform image3D u_certainty;

#include "mlp_weights.glsl"
float mlp_weight(int i) { return mlp_raw_weight(i); }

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
