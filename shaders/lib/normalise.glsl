// features::ChannelNorm::apply in GLSL, shared by features.glsl and the
// feature bank's passes.
#ifndef VOLPAINT_NORMALISE_GLSL
#define VOLPAINT_NORMALISE_GLSL

const float NORM_MIN = -0.5; // features::NORM_MIN
const float NORM_MAX = 1.5;  // features::NORM_MAX

// (raw - offset) * scale: NaN -> 0, otherwise clamped to [NORM_MIN, NORM_MAX].
float normalise_with(float raw, float offset, float scale) {
    precise float t = (raw - offset) * scale;
    // NaN test on the bits: immune to fast-math folding of isnan.
    uint bits = floatBitsToUint(t) & 0x7fffffffu;
    return bits > 0x7f800000u ? 0.0 : clamp(t, NORM_MIN, NORM_MAX);
}

#endif
