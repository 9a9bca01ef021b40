// MLP forward pass, the GLSL twin of classify::mlp (weight layout of
// Mlp::parameters: w1 row-major [h * N_FEATURES + f], then b1, w2, b2).
// The includer defines `float mlp_weight(int i)` (push constants, uniform or
// storage block) and includes features.glsl first.
#ifndef VOLPAINT_MLP_GLSL
#define VOLPAINT_MLP_GLSL

layout(constant_id = 9) const int N_HIDDEN = 8;

const int MLP_B1 = N_HIDDEN * N_FEATURES;
const int MLP_W2 = MLP_B1 + N_HIDDEN;
const int MLP_B2 = MLP_W2 + N_HIDDEN;

// fastmath::SIGMOID_Z_LIMIT: exp(80) and exp(-80) are finite and normal in
// f32, so the logistic never sees Inf and never returns NaN.
const float SIGMOID_Z_LIMIT = 80.0;

// NaN (Inf - Inf in the sums of a net with weights near f32::MAX) maps to
// -SIGMOID_Z_LIMIT, as fastmath::sigmoid does; GLSL's clamp is undefined for
// NaN (lavapipe returned the upper bound). Tested on the bits, immune to
// fast-math folding of isnan.
float sigmoid_safe(float z) {
    bool nan = (floatBitsToUint(z) & 0x7fffffffu) > 0x7f800000u;
    float zc = nan ? -SIGMOID_Z_LIMIT : clamp(z, -SIGMOID_Z_LIMIT, SIGMOID_Z_LIMIT);
    return 1.0 / (1.0 + exp(-zc));
}

// x[f] * w[h * N_FEATURES + f] summed over f with literal indices: after
// specialization the `f < N_FEATURES` tests fold, so the feature array
// stays in registers even where the driver does not unroll a loop (on
// lavapipe a loop over f made 11-input nets ~2.5x slower per hidden unit).
#define MLP_TERM(f) if (f < N_FEATURES) { acc = fma(mlp_weight(row + f), x[f], acc); }

float mlp_hidden_sum(int h, float x[MAX_FEATURES]) {
    int row = h * N_FEATURES;
    float acc = mlp_weight(MLP_B1 + h);
    MLP_TERM(0) MLP_TERM(1) MLP_TERM(2) MLP_TERM(3) MLP_TERM(4) MLP_TERM(5)
    MLP_TERM(6) MLP_TERM(7) MLP_TERM(8) MLP_TERM(9) MLP_TERM(10) MLP_TERM(11)
    MLP_TERM(12) MLP_TERM(13) MLP_TERM(14) MLP_TERM(15) MLP_TERM(16) MLP_TERM(17)
    MLP_TERM(18) MLP_TERM(19) MLP_TERM(20) MLP_TERM(21) MLP_TERM(22) MLP_TERM(23)
#if VOLPAINT_MAX_FEATURES > 24
    MLP_TERM(24) MLP_TERM(25) MLP_TERM(26) MLP_TERM(27) MLP_TERM(28) MLP_TERM(29) MLP_TERM(30) MLP_TERM(31)
    MLP_TERM(32) MLP_TERM(33) MLP_TERM(34) MLP_TERM(35) MLP_TERM(36) MLP_TERM(37) MLP_TERM(38) MLP_TERM(39)
    MLP_TERM(40) MLP_TERM(41) MLP_TERM(42) MLP_TERM(43) MLP_TERM(44) MLP_TERM(45) MLP_TERM(46) MLP_TERM(47)
    MLP_TERM(48) MLP_TERM(49) MLP_TERM(50) MLP_TERM(51) MLP_TERM(52) MLP_TERM(53) MLP_TERM(54) MLP_TERM(55)
    MLP_TERM(56) MLP_TERM(57) MLP_TERM(58) MLP_TERM(59) MLP_TERM(60) MLP_TERM(61) MLP_TERM(62) MLP_TERM(63)
    MLP_TERM(64) MLP_TERM(65) MLP_TERM(66) MLP_TERM(67) MLP_TERM(68) MLP_TERM(69) MLP_TERM(70) MLP_TERM(71)
    MLP_TERM(72) MLP_TERM(73) MLP_TERM(74) MLP_TERM(75) MLP_TERM(76) MLP_TERM(77) MLP_TERM(78) MLP_TERM(79)
    MLP_TERM(80) MLP_TERM(81) MLP_TERM(82) MLP_TERM(83) MLP_TERM(84) MLP_TERM(85) MLP_TERM(86) MLP_TERM(87)
#endif
    return acc;
}

// Hidden units 0-31 with literal indices (MLP_TERM's reason: every weight
// index folds to a constant), a loop for the rest.
#define MLP_UNIT(h) if (h < N_HIDDEN) { o = fma(mlp_weight(MLP_W2 + h), sigmoid_safe(mlp_hidden_sum(h, x)), o); }

float mlp_forward(float x[MAX_FEATURES]) {
    float o = mlp_weight(MLP_B2);
    MLP_UNIT(0) MLP_UNIT(1) MLP_UNIT(2) MLP_UNIT(3) MLP_UNIT(4) MLP_UNIT(5) MLP_UNIT(6) MLP_UNIT(7)
    MLP_UNIT(8) MLP_UNIT(9) MLP_UNIT(10) MLP_UNIT(11) MLP_UNIT(12) MLP_UNIT(13) MLP_UNIT(14)
    MLP_UNIT(15) MLP_UNIT(16) MLP_UNIT(17) MLP_UNIT(18) MLP_UNIT(19) MLP_UNIT(20) MLP_UNIT(21)
    MLP_UNIT(22) MLP_UNIT(23) MLP_UNIT(24) MLP_UNIT(25) MLP_UNIT(26) MLP_UNIT(27) MLP_UNIT(28)
    MLP_UNIT(29) MLP_UNIT(30) MLP_UNIT(31)
    for (int h = 32; h < N_HIDDEN; ++h) {
        o = fma(mlp_weight(MLP_W2 + h), sigmoid_safe(mlp_hidden_sum(h, x)), o);
    }
    return sigmoid_safe(o);
}

#endif
