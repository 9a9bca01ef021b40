#version 450
// Writes material 0's certainty into the alpha channel of the PRE shading
// texture (rgb: the normal from shaders/normals.comp), so a shaded PRE ray
// sample needs one trilinear fetch instead of two: lavapipe pays for every
// texture fetch in the loop body. Run once per certainty image contents
// (gpu::raycast::RayCaster::render_pre); RGBA8 stores round(c * 255), so the
// occupancy grid's bound (max rounded up to 1/255) still covers every value.
// See gpu::raycast::PackParams.
#include "common.glsl"

layout(local_size_x = 8, local_size_y = 8, local_size_z = 4) in;

layout(set = 0, binding = 0) uniform sampler3D u_certainty;
layout(set = 0, binding = 1, rgba8) uniform restrict image3D u_shading;

// Mirrored by gpu::raycast::PackParams.
layout(push_constant) uniform PackParams {
    ivec4 dims; // xyz: volume voxels
} pc;

void main() {
    ivec3 v = ivec3(gl_GlobalInvocationID);
    if (!inside_volume(v, pc.dims.xyz)) {
        return;
    }
    vec4 texel = imageLoad(u_shading, v);
    texel.a = texelFetch(u_certainty, v, 0).r;
    imageStore(u_shading, v, texel);
}
