#version 450
// RBF-SVM preclassification of a feature-bank model, support vectors in
// uniform-block chunks (classify_svm.comp with BANK_FEATURES: the paper's
// inputs computed here, the bank's read from gpu::bank's images).
#define BANK_FEATURES
#include "classify_svm_main.glsl"
