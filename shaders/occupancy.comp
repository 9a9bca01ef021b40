#version 450
// Empty-space skipping for the PRE ray caster: per brick of BRICK³ voxels,
// the largest certainty of each material (x..w = materials 0..3) over the
// brick plus a one-voxel apron (everything a trilinear sample inside the
// brick can touch), rounded UP to the next 1/255 so the RGBA8 value never
// understates it. See gpu::raycast::Occupancy.
#include "common.glsl"

layout(local_size_x = 4, local_size_y = 4, local_size_z = 4) in;

layout(set = 0, binding = 0) uniform sampler3D u_c0;
layout(set = 0, binding = 1) uniform sampler3D u_c1;
layout(set = 0, binding = 2) uniform sampler3D u_c2;
layout(set = 0, binding = 3) uniform sampler3D u_c3;
layout(set = 0, binding = 4, rgba8) writeonly uniform image3D u_occupancy;

// Mirrored by gpu::raycast::OccupancyParams.
layout(push_constant) uniform OccupancyParams {
    ivec4 dims;   // xyz: volume voxels; w: materials (1..4)
    ivec4 bricks; // xyz: brick counts; w: brick side in voxels
} pc;

void main() {
    ivec3 b = ivec3(gl_GlobalInvocationID);
    if (!inside_volume(b, pc.bricks.xyz)) {
        return;
    }
    int side = pc.bricks.w;
    ivec3 lo = max(b * side - 1, ivec3(0));
    ivec3 hi = min(b * side + side, pc.dims.xyz - 1);
    int n = pc.dims.w;
    vec4 m = vec4(0.0);
    for (int z = lo.z; z <= hi.z; ++z) {
        for (int y = lo.y; y <= hi.y; ++y) {
            for (int x = lo.x; x <= hi.x; ++x) {
                ivec3 p = ivec3(x, y, z);
                m.x = max(m.x, texelFetch(u_c0, p, 0).r);
                if (n > 1) {
                    m.y = max(m.y, texelFetch(u_c1, p, 0).r);
                }
                if (n > 2) {
                    m.z = max(m.z, texelFetch(u_c2, p, 0).r);
                }
                if (n > 3) {
                    m.w = max(m.w, texelFetch(u_c3, p, 0).r);
                }
            }
        }
    }
    imageStore(u_occupancy, b, min(ceil(m * 255.0) / 255.0, vec4(1.0)));
}
