//! The orbit camera and primary rays, exactly as DESIGN.md section 2 defines them.

use serde::{Deserialize, Serialize};

/// A 3-vector in f64 (camera math is done in double precision, rays are handed out in f32).
pub type Vec3 = [f64; 3];

pub(crate) fn sub(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub(crate) fn dot(a: Vec3, b: Vec3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn add(a: Vec3, b: Vec3) -> Vec3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
fn scale(a: Vec3, s: f64) -> Vec3 {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub(crate) fn cross(a: Vec3, b: Vec3) -> Vec3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
fn norm(a: Vec3) -> f64 {
    dot(a, a).sqrt()
}
fn normalize(a: Vec3) -> Vec3 {
    let n = norm(a);
    if n > 0.0 {
        scale(a, 1.0 / n)
    } else {
        a
    }
}

/// How rays leave the camera.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub enum Projection {
    /// Rays from the eye through pixel centres (the default).
    #[default]
    Perspective,
    /// Parallel rays along the view direction. The view's half height at the target is
    /// `distance * tan(fov/2)`, so switching projection keeps the target plane's framing.
    Orthographic,
}

/// A look-at camera in world space (DESIGN.md section 2).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Eye position.
    pub eye: Vec3,
    /// Point looked at.
    pub target: Vec3,
    /// Up hint (+z for the orbit camera).
    pub up: Vec3,
    /// Vertical field of view in degrees.
    pub fov_deg: f64,
    /// Perspective or orthographic.
    pub projection: Projection,
}

/// The default azimuth in degrees.
pub const DEFAULT_AZIMUTH: f64 = 30.0;
/// The default elevation in degrees.
pub const DEFAULT_ELEVATION: f64 = 20.0;
/// The default eye distance from the target (world units; the volume's longest edge is 1).
pub const DEFAULT_DISTANCE: f64 = 2.2;
/// The default vertical field of view in degrees.
pub const DEFAULT_FOV: f64 = 35.0;

impl Default for Camera {
    fn default() -> Self {
        Camera::orbit(
            DEFAULT_AZIMUTH,
            DEFAULT_ELEVATION,
            DEFAULT_DISTANCE,
            [0.0; 3],
            DEFAULT_FOV,
        )
    }
}

/// The camera frame: unit forward, right and up' vectors.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    /// `normalize(target - eye)`.
    pub forward: Vec3,
    /// `normalize(forward x up)`.
    pub right: Vec3,
    /// `right x forward`.
    pub up: Vec3,
}

/// One primary ray in world space; `dir` has unit length.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ray {
    /// Start of the ray (the eye for perspective).
    pub origin: Vec3,
    /// Unit direction.
    pub dir: Vec3,
}

impl Camera {
    /// The orbit camera: `eye = target + d (cos el cos az, cos el sin az, sin el)`, up = +z,
    /// angles in degrees.
    pub fn orbit(azimuth_deg: f64, elevation_deg: f64, distance: f64, target: Vec3, fov_deg: f64) -> Camera {
        let (az, el) = (azimuth_deg.to_radians(), elevation_deg.to_radians());
        let off = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
        Camera {
            eye: add(target, scale(off, distance)),
            target,
            up: [0.0, 0.0, 1.0],
            fov_deg,
            projection: Projection::Perspective,
        }
    }

    /// The orthonormal camera frame. When the view direction is parallel to `up` (looking
    /// straight down or up), +y is used as the up hint instead so the frame stays defined.
    pub fn frame(&self) -> Frame {
        let forward = normalize(sub(self.target, self.eye));
        let mut r = cross(forward, self.up);
        if norm(r) < 1e-12 {
            r = cross(forward, [0.0, 1.0, 0.0]);
        }
        let right = normalize(r);
        let up = cross(right, forward);
        Frame { forward, right, up }
    }

    /// The ray through the centre of pixel (px, py) of a `w` x `h` image (row 0 at the top).
    pub fn ray(&self, px: u32, py: u32, w: u32, h: u32) -> Ray {
        self.ray_with(&self.frame(), px, py, w, h)
    }

    /// [`Camera::ray`] with a precomputed [`Frame`].
    pub fn ray_with(&self, f: &Frame, px: u32, py: u32, w: u32, h: u32) -> Ray {
        self.ray_through(f, px as f64 + 0.5, py as f64 + 0.5, w, h)
    }

    /// The ray through image point `(x, y)` of a `w` x `h` image, in pixel units from its top
    /// left corner (pixel `(px, py)`'s centre is `(px + 0.5, py + 0.5)`).
    pub fn ray_through(&self, f: &Frame, x: f64, y: f64, w: u32, h: u32) -> Ray {
        let t = (self.fov_deg.to_radians() * 0.5).tan();
        let aspect = w as f64 / h as f64;
        let u = (2.0 * x / w as f64 - 1.0) * t * aspect;
        let v = (1.0 - 2.0 * y / h as f64) * t;
        match self.projection {
            Projection::Perspective => Ray {
                origin: self.eye,
                dir: normalize(add(f.forward, add(scale(f.right, u), scale(f.up, v)))),
            },
            Projection::Orthographic => {
                let d = norm(sub(self.target, self.eye));
                Ray {
                    origin: add(self.eye, add(scale(f.right, u * d), scale(f.up, v * d))),
                    dir: f.forward,
                }
            }
        }
    }

    /// The image point `(x, y)` of a `w` x `h` image (pixel units, as [`Camera::ray_through`]
    /// takes them) whose ray passes through world point `p`: its inverse. `None` for a point at
    /// or behind the eye (perspective), whose ray does not exist.
    pub fn image_point(&self, f: &Frame, p: Vec3, w: u32, h: u32) -> Option<[f64; 2]> {
        let t = (self.fov_deg.to_radians() * 0.5).tan();
        let aspect = w as f64 / h as f64;
        let d = sub(p, self.eye);
        let depth = match self.projection {
            Projection::Perspective => dot(d, f.forward),
            Projection::Orthographic => norm(sub(self.target, self.eye)),
        };
        // NaN (a degenerate camera) counts as behind.
        if depth.is_nan() || depth <= 1e-9 {
            return None;
        }
        Some([
            (dot(d, f.right) / (depth * t * aspect) + 1.0) * w as f64 * 0.5,
            (1.0 - dot(d, f.up) / (depth * t)) * h as f64 * 0.5,
        ])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: Vec3, b: Vec3) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() < 1e-12)
    }

    /// `image_point` inverts `ray_through`: a point along the ray through an image point maps
    /// back to it; a point behind a perspective eye has no image point.
    #[test]
    fn image_point_inverts_ray_through() {
        for projection in [Projection::Perspective, Projection::Orthographic] {
            let c = Camera {
                projection,
                ..Camera::orbit(40.0, 25.0, 2.5, [0.1, -0.2, 0.05], 50.0)
            };
            let f = c.frame();
            for (x, y) in [(0.0, 0.0), (13.25, 40.5), (95.9, 63.1)] {
                let r = c.ray_through(&f, x, y, 96, 64);
                for t in [0.5, 2.0, 4.0] {
                    let p = add(r.origin, scale(r.dir, t));
                    let [px, py] = c.image_point(&f, p, 96, 64).unwrap();
                    assert!(
                        (px - x).abs() < 1e-9 && (py - y).abs() < 1e-9,
                        "{projection:?}: {px},{py}"
                    );
                }
            }
            let behind = sub(c.eye, f.forward);
            assert_eq!(
                c.image_point(&f, behind, 96, 64).is_none(),
                projection == Projection::Perspective
            );
        }
    }

    #[test]
    fn orbit_eye_matches_the_formula() {
        let c = Camera::orbit(90.0, 0.0, 2.0, [0.0; 3], 35.0);
        assert!(close(c.eye, [0.0, 2.0, 0.0]));
        let c = Camera::orbit(0.0, 90.0, 3.0, [1.0, 0.0, 0.0], 35.0);
        assert!(close(c.eye, [1.0, 0.0, 3.0]));
        // Looking straight down still gives an orthonormal frame.
        let f = c.frame();
        assert!((norm(f.right) - 1.0).abs() < 1e-12 && (norm(f.up) - 1.0).abs() < 1e-12);
    }

    #[test]
    fn centre_ray_looks_at_the_target_and_row_zero_is_up() {
        // Eye on +x looking at the origin: forward = -x, right = -x cross z = +y, up' = +z.
        let c = Camera::orbit(0.0, 0.0, 2.0, [0.0; 3], 90.0);
        let f = c.frame();
        assert!(close(f.forward, [-1.0, 0.0, 0.0]));
        assert!(close(f.right, [0.0, 1.0, 0.0]));
        assert!(close(f.up, [0.0, 0.0, 1.0]));
        // A 1x1 image's only ray goes through the target.
        assert!(close(c.ray(0, 0, 1, 1).dir, [-1.0, 0.0, 0.0]));
        // 2x2 image, fov 90: pixel (0,0) has u = -0.5, v = +0.5 (top left).
        let r = c.ray(0, 0, 2, 2);
        let expect = normalize([-1.0, -0.5, 0.5]);
        assert!(close(r.dir, expect), "{:?}", r.dir);
        // Aspect ratio scales u only.
        let r = c.ray(0, 0, 4, 2);
        let expect = normalize([-1.0, -1.5, 0.5]);
        assert!(close(r.dir, expect), "{:?}", r.dir);
    }

    #[test]
    fn orthographic_rays_are_parallel() {
        let mut c = Camera::orbit(0.0, 0.0, 2.0, [0.0; 3], 90.0);
        c.projection = Projection::Orthographic;
        let a = c.ray(0, 0, 2, 2);
        let b = c.ray(1, 1, 2, 2);
        assert!(close(a.dir, b.dir));
        // Half height at the target is d tan(45) = 2, pixel centres at +-1.
        assert!(close(a.origin, [2.0, -1.0, 1.0]));
        assert!(close(b.origin, [2.0, 1.0, -1.0]));
    }
}
