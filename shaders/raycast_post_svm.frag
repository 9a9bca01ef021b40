#version 450
// Postclassified ray casting with RBF-SVMs per ray sample (support vectors
// in a storage buffer; see lib/raycast_main.glsl and gpu::raycast).
#define MODE_POST
#define CLASSIFIER_SVM
#include "raycast_main.glsl"
