//! RBF-kernel C-SVC trained by SMO. (To be written.)
