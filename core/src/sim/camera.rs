//! The UAV's body-fixed, down-facing pinhole camera (docs/method.md §2 [choice]).
//!
//! Frames: world x forward, y left, z up; the UAV's yaw is fixed at 0. The camera looks along
//! the body's −z axis with the image's top towards the body's +x (forward) and its right
//! towards the body's −y, so with a level UAV the image axes stay aligned with the world axes:
//! image column u grows to the world's right (−y), image row v grows backwards (−x).

use crate::math;
use serde::{Deserialize, Serialize};

/// The UAV's attitude: pitch about +y (positive tilts the nose down, towards +x) then roll
/// about +x (positive tilts the thrust towards −y). Yaw is always 0.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Attitude {
    /// Rotation about the world y axis, radians.
    pub pitch: f64,
    /// Rotation about the body x axis, radians.
    pub roll: f64,
}

impl Attitude {
    /// The body-to-world rotation matrix `R = R_y(pitch) · R_x(roll)`, row-major.
    pub fn matrix(self) -> [[f64; 3]; 3] {
        let (sp, cp) = math::sin_cos(self.pitch);
        let (sr, cr) = math::sin_cos(self.roll);
        [[cp, sp * sr, sp * cr], [0.0, cr, -sr], [-sp, cp * sr, cp * cr]]
    }

    /// The thrust direction (the body's +z axis) in world coordinates.
    pub fn thrust_direction(self) -> [f64; 3] {
        let r = self.matrix();
        [r[0][2], r[1][2], r[2][2]]
    }
}

/// Camera intrinsics: image size and field of view.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Image width in pixels (640).
    pub width: f64,
    /// Image height in pixels (360).
    pub height: f64,
    /// Vertical field of view in degrees (60°, which makes the horizontal one ≈ 92°).
    pub vertical_fov_degrees: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig { width: 640.0, height: 360.0, vertical_fov_degrees: 60.0 }
    }
}

/// A pinhole camera with its focal length in pixels precomputed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    config: CameraConfig,
    focal_pixels: f64,
}

impl Camera {
    /// A camera for the given intrinsics.
    pub fn new(config: CameraConfig) -> Self {
        let half_fov = config.vertical_fov_degrees.to_radians() / 2.0;
        Camera { config, focal_pixels: config.height / 2.0 / math::tan(half_fov) }
    }

    /// The focal length in pixels.
    pub fn focal_pixels(&self) -> f64 {
        self.focal_pixels
    }

    /// Image width in pixels.
    pub fn width(&self) -> f64 {
        self.config.width
    }

    /// Image height in pixels.
    pub fn height(&self) -> f64 {
        self.config.height
    }

    /// Project a world point seen from a camera at `position` with `attitude`. `None` when the
    /// point is behind the image plane.
    pub fn project(
        &self,
        position: [f64; 3],
        attitude: Attitude,
        point: [f64; 3],
    ) -> Option<[f64; 2]> {
        let r = attitude.matrix();
        let offset = [point[0] - position[0], point[1] - position[1], point[2] - position[2]];
        // Body coordinates: d = Rᵀ · offset.
        let body = |column: usize| -> f64 {
            r[0][column] * offset[0] + r[1][column] * offset[1] + r[2][column] * offset[2]
        };
        let (body_x, body_y, body_z) = (body(0), body(1), body(2));
        let depth = -body_z;
        if depth <= 1e-6 {
            return None;
        }
        let u = self.config.width / 2.0 + self.focal_pixels * (-body_y) / depth;
        let v = self.config.height / 2.0 + self.focal_pixels * (-body_x) / depth;
        Some([u, v])
    }

    /// Whether an image point lies inside the image.
    pub fn contains(&self, pixel: [f64; 2]) -> bool {
        (0.0..=self.config.width).contains(&pixel[0])
            && (0.0..=self.config.height).contains(&pixel[1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: [f64; 2], b: [f64; 2]) -> bool {
        (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9
    }

    /// Hand-worked: vertical FOV 60° over 360 rows gives f = 180 / tan 30° = 311.769 px.
    const FOCAL: f64 = 311.769_145_362_398;

    #[test]
    fn level_camera_projects_hand_computed_points() {
        let camera = Camera::new(CameraConfig::default());
        assert!((camera.focal_pixels() - FOCAL).abs() < 1e-9);
        let level = Attitude::default();
        let uav = [0.0, 0.0, 10.0];
        // Straight below: the image centre.
        assert!(close(camera.project(uav, level, [0.0, 0.0, 0.0]).unwrap(), [320.0, 180.0]));
        // 2 m forward and 1 m left at 10 m: up by f·2/10 and left by f·1/10.
        let pixel = camera.project(uav, level, [2.0, 1.0, 0.0]).unwrap();
        assert!(close(pixel, [320.0 - FOCAL * 0.1, 180.0 - FOCAL * 0.2]), "{pixel:?}");
        // 3 m right and 1.5 m back at 5 m.
        let pixel = camera.project([1.0, 1.0, 5.0], level, [-0.5, -2.0, 0.0]).unwrap();
        assert!(close(pixel, [320.0 + FOCAL * 0.6, 180.0 + FOCAL * 0.3]), "{pixel:?}");
        // Above the camera: not projectable.
        assert!(camera.project(uav, level, [0.0, 0.0, 11.0]).is_none());
    }

    #[test]
    fn tilt_moves_the_point_below_the_uav_by_f_tan_tilt() {
        let camera = Camera::new(CameraConfig::default());
        let uav = [4.0, -3.0, 8.0];
        let below = [4.0, -3.0, 0.0];
        let ten = 10f64.to_radians();
        // Nose down by 10°: the camera axis swings backwards, so the nadir appears higher.
        let pitched = Attitude { pitch: ten, roll: 0.0 };
        let pixel = camera.project(uav, pitched, below).unwrap();
        assert!(close(pixel, [320.0, 180.0 - FOCAL * ten.tan()]), "{pixel:?}");
        // Rolled by 10° (thrust towards −y): the camera axis swings to +y (left in the image).
        let rolled = Attitude { pitch: 0.0, roll: ten };
        let pixel = camera.project(uav, rolled, below).unwrap();
        assert!(close(pixel, [320.0 + FOCAL * ten.tan(), 180.0]), "{pixel:?}");
    }

    #[test]
    fn thrust_tilts_towards_the_direction_of_acceleration() {
        let forward = Attitude { pitch: 0.2, roll: 0.0 }.thrust_direction();
        assert!(forward[0] > 0.0 && forward[1].abs() < 1e-12);
        let rightward = Attitude { pitch: 0.0, roll: 0.2 }.thrust_direction();
        assert!(rightward[1] < 0.0 && rightward[0].abs() < 1e-12);
    }

    #[test]
    fn image_bounds_are_inclusive() {
        let camera = Camera::new(CameraConfig::default());
        assert!(camera.contains([0.0, 0.0]));
        assert!(camera.contains([640.0, 360.0]));
        assert!(!camera.contains([-0.1, 10.0]));
        assert!(!camera.contains([10.0, 360.1]));
    }
}
