//! Orbit camera for the ray caster (glam, f32), deterministic so tests and
//! `--camera azimuth,elevation,distance` reproduce a view exactly.
//!
//! Frame: the volume's physical box `[0, box_mm]` (spacing × dims, voxel
//! edges at 0 and box_mm); the camera orbits the box centre (plus a pan
//! offset). Azimuth 0, elevation 0 puts the eye on the +z side looking along
//! −z with +y up and +x to the right of the image; positive azimuth turns the
//! eye towards +x, positive elevation raises it towards +y. The distance is
//! in units of the box's bounding-sphere radius (half its diagonal), so one
//! `--camera` value frames volumes of any size alike.

use glam::{Mat4, Vec2, Vec3};

/// Elevation is kept inside ±89.9°: at ±90° the up vector is parallel to
/// the view direction and the view matrix degenerates.
pub const MAX_ELEVATION_DEG: f32 = 89.9;

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum CameraError {
    #[error("camera: expected azimuth,elevation,distance in degrees, degrees and bounding radii (e.g. 30,20,4), got {0:?}")]
    Syntax(String),
    #[error("camera: {what} must be finite{extra}, got {value}")]
    OutOfRange {
        what: &'static str,
        extra: &'static str,
        value: f32,
    },
}

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OrbitCamera {
    pub azimuth_deg: f32,
    /// Clamped to ±[`MAX_ELEVATION_DEG`] when the view is built.
    pub elevation_deg: f32,
    /// Eye distance from the target in bounding-sphere radii (> 0).
    pub distance: f32,
    /// Vertical field of view.
    pub fov_y_deg: f32,
    /// Target offset from the box centre in bounding radii, along the
    /// image's right and up directions.
    pub pan: Vec2,
}

impl Default for OrbitCamera {
    /// A three-quarter view; at distance 4 the bounding sphere (half-angle
    /// asin(1/4) ≈ 14.5°) fits the 30° field of view.
    fn default() -> Self {
        OrbitCamera {
            azimuth_deg: 30.0,
            elevation_deg: 20.0,
            distance: 4.0,
            fov_y_deg: 30.0,
            pan: Vec2::ZERO,
        }
    }
}

impl std::str::FromStr for OrbitCamera {
    type Err = CameraError;

    /// `azimuth,elevation,distance`, e.g. `30,20,4`.
    fn from_str(s: &str) -> Result<Self, CameraError> {
        let parts: Vec<&str> = s.split(',').map(str::trim).collect();
        let [az, el, dist] = parts.as_slice() else {
            return Err(CameraError::Syntax(s.to_owned()));
        };
        let parse = |p: &str| {
            p.parse::<f32>()
                .map_err(|_| CameraError::Syntax(s.to_owned()))
        };
        let camera = OrbitCamera {
            azimuth_deg: parse(az)?,
            elevation_deg: parse(el)?,
            distance: parse(dist)?,
            ..OrbitCamera::default()
        };
        camera.validate()?;
        Ok(camera)
    }
}

impl OrbitCamera {
    pub fn new(azimuth_deg: f32, elevation_deg: f32, distance: f32) -> OrbitCamera {
        OrbitCamera {
            azimuth_deg,
            elevation_deg,
            distance,
            ..OrbitCamera::default()
        }
    }

    pub fn validate(&self) -> Result<(), CameraError> {
        let finite = |what, value: f32| {
            if value.is_finite() {
                Ok(())
            } else {
                Err(CameraError::OutOfRange {
                    what,
                    extra: "",
                    value,
                })
            }
        };
        finite("azimuth", self.azimuth_deg)?;
        finite("elevation", self.elevation_deg)?;
        finite("pan x", self.pan.x)?;
        finite("pan y", self.pan.y)?;
        if !(self.distance.is_finite() && self.distance > 0.0) {
            return Err(CameraError::OutOfRange {
                what: "distance",
                extra: " and > 0",
                value: self.distance,
            });
        }
        if !(self.fov_y_deg.is_finite() && self.fov_y_deg > 0.0 && self.fov_y_deg < 180.0) {
            return Err(CameraError::OutOfRange {
                what: "field of view",
                extra: " and in (0, 180) degrees",
                value: self.fov_y_deg,
            });
        }
        Ok(())
    }

    /// Turns the eye around the target (degrees).
    pub fn orbit(&mut self, d_azimuth_deg: f32, d_elevation_deg: f32) {
        self.azimuth_deg += d_azimuth_deg;
        self.elevation_deg =
            (self.elevation_deg + d_elevation_deg).clamp(-MAX_ELEVATION_DEG, MAX_ELEVATION_DEG);
    }

    /// Multiplies the distance by `factor` (< 1 moves closer); non-positive
    /// or non-finite factors are ignored.
    pub fn zoom(&mut self, factor: f32) {
        if factor.is_finite() && factor > 0.0 {
            self.distance *= factor;
        }
    }

    /// Moves the target in the image plane (bounding radii).
    pub fn pan_by(&mut self, right: f32, up: f32) {
        self.pan += Vec2::new(right, up);
    }

    /// Unit vector from the target towards the eye.
    fn back(&self) -> Vec3 {
        let az = self.azimuth_deg.to_radians();
        let el = self
            .elevation_deg
            .clamp(-MAX_ELEVATION_DEG, MAX_ELEVATION_DEG)
            .to_radians();
        Vec3::new(el.cos() * az.sin(), el.sin(), el.cos() * az.cos())
    }

    /// Eye and target in box millimetres.
    pub fn eye_and_target_mm(&self, box_mm: Vec3) -> (Vec3, Vec3) {
        let radius = 0.5 * box_mm.length();
        let back = self.back();
        let right = Vec3::Y.cross(back).normalize();
        let up = back.cross(right);
        let target = 0.5 * box_mm + radius * (self.pan.x * right + self.pan.y * up);
        (target + radius * self.distance * back, target)
    }

    /// `projection × view` into Vulkan clip space (depth 0..1, y down, so
    /// clip y matches framebuffer rows) for an image of `aspect` = width / height.
    pub fn clip_from_world(&self, box_mm: Vec3, aspect: f32) -> Mat4 {
        let (eye, target) = self.eye_and_target_mm(box_mm);
        let radius = 0.5 * box_mm.length();
        let view = glam::camera::rh::view::look_at_mat4(eye, target, Vec3::Y);
        // No depth buffer: near/far only bound the unprojection's precision.
        let near = 0.01 * radius;
        let far = radius * (self.distance + 2.0);
        let projection = glam::camera::rh::proj::vulkan::perspective(
            self.fov_y_deg.to_radians(),
            aspect,
            near,
            far,
        );
        projection * view
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_rejects() {
        let c: OrbitCamera = "10, -20,3.5".parse().expect("valid");
        assert_eq!(
            (c.azimuth_deg, c.elevation_deg, c.distance),
            (10.0, -20.0, 3.5)
        );
        assert!("10,20".parse::<OrbitCamera>().is_err());
        assert!("a,b,c".parse::<OrbitCamera>().is_err());
        assert!("0,0,0".parse::<OrbitCamera>().is_err());
        assert!("0,0,-1".parse::<OrbitCamera>().is_err());
        assert!("0,0,inf".parse::<OrbitCamera>().is_err());
    }

    #[test]
    fn front_view_looks_down_minus_z_with_x_right() {
        let box_mm = Vec3::new(10.0, 20.0, 30.0);
        let camera = OrbitCamera::new(0.0, 0.0, 4.0);
        let (eye, target) = camera.eye_and_target_mm(box_mm);
        assert!((target - 0.5 * box_mm).length() < 1e-5);
        let radius = 0.5 * box_mm.length();
        assert!((eye - (target + Vec3::Z * 4.0 * radius)).length() < 1e-3);
        let m = camera.clip_from_world(box_mm, 1.0);
        // A point right of the centre (+x) lands right of the image centre,
        // one above it (+y) above (Vulkan clip y points down).
        let right = m.project_point3(target + Vec3::X);
        let above = m.project_point3(target + Vec3::Y);
        assert!(right.x > 0.0 && right.y.abs() < 1e-5);
        assert!(above.y < 0.0 && above.x.abs() < 1e-5);
    }

    #[test]
    fn orbit_clamps_elevation() {
        let mut c = OrbitCamera::default();
        c.orbit(0.0, 500.0);
        assert_eq!(c.elevation_deg, MAX_ELEVATION_DEG);
        c.zoom(0.5);
        assert_eq!(c.distance, 2.0);
        c.zoom(-1.0);
        assert_eq!(c.distance, 2.0);
    }
}
