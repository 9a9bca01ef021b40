//! Cutting planes: plain geometry in the volume's box millimetres (the box
//! spans `0..dims × spacing_mm`). The ray caster clips rays with them, the
//! brick-restricted classification ([`crate::classify::region`]) skips the
//! bricks they cut away, and the viewer and CLI make them.

use glam::Vec3;

/// A cutting plane in box millimetres: keeps points p with
/// `normal · p + offset_mm ≥ 0`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CuttingPlane {
    pub normal: Vec3,
    pub offset_mm: f32,
}

impl CuttingPlane {
    /// The plane through `point_mm` keeping the side `keep_towards` points to.
    pub fn through(point_mm: Vec3, keep_towards: Vec3) -> CuttingPlane {
        CuttingPlane {
            normal: keep_towards,
            offset_mm: -keep_towards.dot(point_mm),
        }
    }

    /// The axis-aligned plane at `position_mm` along `axis` (0 = x, 1 = y,
    /// 2 = z), keeping the side above (`keep_above`) or below it.
    pub fn axis(axis: usize, position_mm: f32, keep_above: bool) -> CuttingPlane {
        let mut normal = Vec3::ZERO;
        normal[axis.min(2)] = if keep_above { 1.0 } else { -1.0 };
        CuttingPlane {
            normal,
            offset_mm: -normal[axis.min(2)] * position_mm,
        }
    }
}
