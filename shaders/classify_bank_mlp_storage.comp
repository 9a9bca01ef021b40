#version 450
// MLP preclassification of a feature-bank model, weights from the storage
// variant: the paper's inputs computed here, the bank's read from the
// images gpu::bank made (see lib/features.glsl, BANK_FEATURES).
#define WEIGHTS_STORAGE
#define BANK_FEATURES
#include "classify_mlp_main.glsl"
