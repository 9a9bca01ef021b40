#version 450
// MLP preclassification, weights from the uniform variant (see
// lib/classify_mlp_main.glsl and gpu::classify::WeightSource).
#define WEIGHTS_UNIFORM
#include "classify_mlp_main.glsl"
