//! 3-layer perceptron trained incrementally by back-propagation. (To be written.)
