#version 450
// MLP preclassification, weights from the push variant (see
// lib/classify_mlp_main.glsl and gpu::classify::WeightSource).
#define WEIGHTS_PUSH
#include "classify_mlp_main.glsl"
