#version 450
// Structure tensor of the feature bank (gpu::bank), first half: the
// Gaussian gradient at sigma (x passes of the z/y-filtered planes) and its
// six products, scaled per mm and by sigma, (k_p g_p)(k_q g_q) for
// (p, q) = xx, yy, zz, xy, xz, yz, as in features::bank's compute_raw. The
// products are then smoothed at the outer scale by bank_conv.comp (z, y)
// and bank_combine.comp (x).
#include "common.glsl"

layout(local_size_x = 64, local_size_y = 4, local_size_z = 1) in;

// z/y-filtered planes: orders (z, y) = (0, 0), (0, 1), (1, 0).
layout(set = 0, binding = 0, r32f) readonly uniform image3D u_zy00;
layout(set = 0, binding = 1, r32f) readonly uniform image3D u_zy01;
layout(set = 0, binding = 2, r32f) readonly uniform image3D u_zy10;
// Products xx, yy, zz, xy, xz, yz.
layout(set = 0, binding = 3, r32f) writeonly uniform image3D u_xx;
layout(set = 0, binding = 4, r32f) writeonly uniform image3D u_yy;
layout(set = 0, binding = 5, r32f) writeonly uniform image3D u_zz;
layout(set = 0, binding = 6, r32f) writeonly uniform image3D u_xy;
layout(set = 0, binding = 7, r32f) writeonly uniform image3D u_xz;
layout(set = 0, binding = 8, r32f) writeonly uniform image3D u_yz;
layout(std430, set = 0, binding = 9) readonly restrict buffer BankTaps {
    float taps[];
} s_taps;

// Mirrored by gpu::gpu_data::BankProductsParams.
layout(push_constant) uniform BankProductsParams {
    ivec4 dims;     // xyz: grid voxels
    vec4 k;         // xyz: sigma_mm / spacing_mm per axis
    int x_order0;   // x kernels at sigma: order 0 and order 1 (tap offsets)
    int x_order1;
    int radius;
    int pad;
} pc;

float plane_load(int plane, ivec3 q) {
    if (plane == 0) {
        return imageLoad(u_zy00, q).x;
    } else if (plane == 1) {
        return imageLoad(u_zy01, q).x;
    }
    return imageLoad(u_zy10, q).x;
}

#include "bank_x.glsl"

void main() {
    ivec3 p = ivec3(gl_GlobalInvocationID);
    if (!inside_volume(p, pc.dims.xyz)) {
        return;
    }
    int nx = pc.dims.x;
    precise vec3 g = vec3(conv_x(0, p, nx, pc.x_order1, pc.radius, true),
                          conv_x(1, p, nx, pc.x_order0, pc.radius, false),
                          conv_x(2, p, nx, pc.x_order0, pc.radius, false));
    precise vec3 s = pc.k.xyz * g;
    precise float xx = s.x * s.x;
    precise float yy = s.y * s.y;
    precise float zz = s.z * s.z;
    precise float xy = s.x * s.y;
    precise float xz = s.x * s.z;
    precise float yz = s.y * s.z;
    imageStore(u_xx, p, vec4(xx));
    imageStore(u_yy, p, vec4(yy));
    imageStore(u_zz, p, vec4(zz));
    imageStore(u_xy, p, vec4(xy));
    imageStore(u_xz, p, vec4(xz));
    imageStore(u_yz, p, vec4(yz));
}
