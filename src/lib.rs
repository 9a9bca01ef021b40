//! volpaint: painting-based, high-dimensional classification of volume data,
//! after Tzeng, Lum & Ma, "An Intelligent System Approach to Higher-Dimensional
//! Classification of Volume Data" (IEEE TVCG 2005).
//!
//! Data flows one way: [`volume`] → [`features`] → ([`paint`] → samples →
//! [`classify`] training) → classify a whole volume → certainty volume.

pub mod app;
pub mod bench;
pub mod bricks;
pub mod classify;
pub mod cli;
pub mod features;
pub mod gpu;
pub mod paint;
pub mod progress;
pub mod remote;
pub mod viewer;
pub mod volume;
