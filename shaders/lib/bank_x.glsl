// The x pass of the feature bank's separable filters, fused into the
// pointwise passes that use its result (gpu::bank): the same kernel form,
// tap order and separate roundings as bank_conv.comp and the CPU's
// features::filters::conv_row, so the result is the CPU's bit for bit.
// Neighbouring invocations read neighbouring x, so the taps come from the
// texture cache without a shared-memory tile. The includer defines
// `float plane_load(int plane, ivec3 q)` and declares s_taps (BankTaps).
#ifndef VOLPAINT_BANK_X_GLSL
#define VOLPAINT_BANK_X_GLSL

// Kernel `tap_offset` (centre then `radius` side taps) along x at voxel p
// of plane `plane`, clamp-to-edge on a grid `nx` voxels wide.
float conv_x(int plane, ivec3 p, int nx, int tap_offset, int radius, bool antisymmetric) {
    precise float o = s_taps.taps[tap_offset] * plane_load(plane, p);
    for (int k = 1; k <= radius; ++k) {
        float w = s_taps.taps[tap_offset + k];
        float a = plane_load(plane, ivec3(min(p.x + k, nx - 1), p.yz));
        float b = plane_load(plane, ivec3(max(p.x - k, 0), p.yz));
        precise float pair = antisymmetric ? a - b : a + b;
        precise float term = w * pair;
        o = o + term;
    }
    return o;
}

#endif
