#version 450
// RBF-SVM preclassification, support vectors from uniform-block chunks
// (see lib/classify_svm_main.glsl).
#include "classify_svm_main.glsl"
