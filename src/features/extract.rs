//! CPU feature extraction (reference for the GPU shaders). (To be written.)
