#version 450
// MLP preclassification, weights from the storage variant (see
// lib/classify_mlp_main.glsl and gpu::classify::WeightSource).
#define WEIGHTS_STORAGE
#include "classify_mlp_main.glsl"
