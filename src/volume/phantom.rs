//! The procedural default data set. (To be written.)
