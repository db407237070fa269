//! Synthetic downward-camera frames for the detector's tests and the `lvs` benchmark: a cluttered
//! ground (value noise, rectangles, bars, lines and marker-like block clusters), the UGV's grey
//! top plate with the marker at a pinhole pose, sampled 2x2 per pixel, plus uniform sensor noise.
//! Not part of the crate's API (hidden from the docs): it exists so that the benchmark measures
//! on the frames the tests check.
//!
//! The randomness comes from the caller through [`Draw`], so that the tests keep drawing from
//! their seeded generators (the crate itself depends on no random number crate).

use std::ops::Range;

use image::{GrayImage, Luma};
use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

use super::template::bilinear;
use super::Detection;
use crate::marker::{generate, MARKER_SIDE_M};

/// Husky top plate, metres (long side along the marker's x).
pub const PLATE_M: [f64; 2] = [0.99, 0.67];
/// Grey level of the plate around the marker.
pub const PLATE_GREY: f64 = 90.0;

/// A source of uniform random numbers (implemented by the tests and the benchmark over their
/// seeded generators).
pub trait Draw {
    /// Uniform in `range` (half open).
    fn uniform(&mut self, range: Range<f64>) -> f64;
    /// Uniform integer in `range` (half open).
    fn int(&mut self, range: Range<i32>) -> i32;
    /// True with probability `p`.
    fn chance(&mut self, p: f64) -> bool;
}

/// A downward pinhole camera: frame size and focal length, principal point at the centre.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    /// Frame width, pixels.
    pub width_px: u32,
    /// Frame height, pixels.
    pub height_px: u32,
    /// Focal length, pixels.
    pub focal_px: f64,
}

impl Camera {
    /// A camera with a 120° horizontal field of view.
    pub fn wide(width_px: u32, height_px: u32) -> Self {
        Self {
            width_px,
            height_px,
            focal_px: f64::from(width_px) / 2.0 / 3f64.sqrt(),
        }
    }

    /// Width over 320 px: clutter is scaled by it, so that frames of any size show the same
    /// kind of scene.
    fn scale(&self) -> f64 {
        f64::from(self.width_px) / 320.0
    }
}

/// A marker pose: the plane (metres, marker centre at the origin) to frame pixels.
#[derive(Clone, Debug, PartialEq)]
pub struct Pose {
    /// Plane metres to homogeneous frame pixels.
    pub plane_to_px: Matrix3<f64>,
    /// Where the marker centre is in the frame, pixels.
    pub center_px: [f64; 2],
}

impl Pose {
    /// The marker's corners in the frame (top-left, top-right, bottom-right, bottom-left of the
    /// marker image), pixels.
    pub fn corners_px(&self) -> [[f64; 2]; 4] {
        let h = MARKER_SIDE_M / 2.0;
        [[-h, -h], [h, -h], [h, h], [-h, h]].map(|[x, y]| {
            let q = self.plane_to_px * Vector3::new(x, y, 1.0);
            [q.x / q.z, q.y / q.z]
        })
    }

    /// Whether the whole marker is inside the frame of `camera` (corners within the pixel area).
    pub fn fully_visible(&self, camera: &Camera) -> bool {
        let (w, h) = (
            f64::from(camera.width_px) - 0.5,
            f64::from(camera.height_px) - 0.5,
        );
        self.corners_px()
            .iter()
            .all(|c| (-0.5..w).contains(&c[0]) && (-0.5..h).contains(&c[1]))
    }
}

/// A pinhole view of the marker: `size_px` wide at the centre's depth, rotated by `yaw_deg`
/// in its plane, the camera tilted by `tilt_deg` about a random horizontal axis, the centre
/// at a random place where most of the marker is in the frame.
pub fn pose(
    rng: &mut impl Draw,
    camera: &Camera,
    size_px: f64,
    yaw_deg: f64,
    tilt_deg: f64,
) -> Pose {
    let axis_angle = rng.uniform(0.0..std::f64::consts::TAU);
    let half = 0.35 * size_px;
    let range = |n: u32| {
        let n = f64::from(n);
        if half < n / 2.0 - 2.0 {
            (half, n - half)
        } else {
            (n / 2.0 - 2.0, n / 2.0 + 2.0)
        }
    };
    let (x0, x1) = range(camera.width_px);
    let (y0, y1) = range(camera.height_px);
    let center = [rng.uniform(x0..x1), rng.uniform(y0..y1)];
    pose_at(camera, size_px, yaw_deg, tilt_deg, axis_angle, center)
}

/// The pose of [`pose`] with everything given: the tilt about the horizontal axis at
/// `tilt_axis_rad` from the image x axis, the marker centre at `center_px`.
pub fn pose_at(
    camera: &Camera,
    size_px: f64,
    yaw_deg: f64,
    tilt_deg: f64,
    tilt_axis_rad: f64,
    center_px: [f64; 2],
) -> Pose {
    let f = camera.focal_px;
    let depth_m = f * MARKER_SIDE_M / size_px;
    let axis = Unit::new_normalize(Vector3::new(tilt_axis_rad.cos(), tilt_axis_rad.sin(), 0.0));
    let r = Rotation3::from_axis_angle(&axis, tilt_deg.to_radians())
        * Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians());
    let (cx, cy) = (
        f64::from(camera.width_px) / 2.0 - 0.5,
        f64::from(camera.height_px) / 2.0 - 0.5,
    );
    let t = Vector3::new((center_px[0] - cx) / f, (center_px[1] - cy) / f, 1.0) * depth_m;
    let k = Matrix3::new(f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0);
    let rm = r.matrix();
    let rt = Matrix3::from_columns(&[rm.column(0).into(), rm.column(1).into(), t]);
    Pose {
        plane_to_px: k * rt,
        center_px,
    }
}

/// Plane metres to template pixels of a `side_px` marker image.
fn plane_to_texture(x_m: f64, y_m: f64, side_px: f64) -> [f64; 2] {
    [
        (x_m / MARKER_SIDE_M + 0.5) * side_px - 0.5,
        (y_m / MARKER_SIDE_M + 0.5) * side_px - 0.5,
    ]
}

/// Value noise plus rectangles, rotated bars, lines and little block clusters that look like
/// bits of a marker: plenty of corners that are not the marker. Row-major grey levels.
pub fn background(rng: &mut impl Draw, camera: &Camera) -> Vec<f64> {
    let (w, h) = (camera.width_px as usize, camera.height_px as usize);
    let (wf, hf, k) = (w as f64, h as f64, camera.scale());
    let cell = rng.uniform(12.0 * k..48.0 * k);
    let gw = (wf / cell) as usize + 2;
    let gh = (hf / cell) as usize + 2;
    let grid: Vec<f64> = (0..gw * gh).map(|_| rng.uniform(40.0..210.0)).collect();
    let mut px = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let (gx, gy) = (x as f64 / cell, y as f64 / cell);
            let (ix, iy) = (gx as usize, gy as usize);
            let (fx, fy) = (gx - ix as f64, gy - iy as f64);
            let g = |i: usize, j: usize| grid[j * gw + i];
            let top = g(ix, iy) * (1.0 - fx) + g(ix + 1, iy) * fx;
            let bottom = g(ix, iy + 1) * (1.0 - fx) + g(ix + 1, iy + 1) * fx;
            px[y * w + x] = top * (1.0 - fy) + bottom * fy;
        }
    }
    let fill = |px: &mut Vec<f64>, inside: &dyn Fn(f64, f64) -> bool, value: f64| {
        for y in 0..h {
            for x in 0..w {
                if inside(x as f64, y as f64) {
                    px[y * w + x] = value;
                }
            }
        }
    };
    for _ in 0..rng.int(8..20) {
        let (x0, y0) = (rng.uniform(-20.0 * k..wf), rng.uniform(-20.0 * k..hf));
        let (rw, rh) = (
            rng.uniform(5.0 * k..80.0 * k),
            rng.uniform(5.0 * k..80.0 * k),
        );
        let a: f64 = rng.uniform(0.0..std::f64::consts::PI);
        let (c, s) = (a.cos(), a.sin());
        let value = if rng.chance(0.5) {
            rng.uniform(0.0..60.0)
        } else {
            rng.uniform(150.0..255.0)
        };
        let inside = move |x: f64, y: f64| {
            let (dx, dy) = (x - x0, y - y0);
            let (u, v) = (c * dx + s * dy, -s * dx + c * dy);
            (0.0..rw).contains(&u) && (0.0..rh).contains(&v)
        };
        fill(&mut px, &inside, value);
    }
    for _ in 0..rng.int(3..8) {
        let (x0, y0) = (rng.uniform(0.0..wf), rng.uniform(0.0..hf));
        let a: f64 = rng.uniform(0.0..std::f64::consts::PI);
        let (c, s) = (a.cos(), a.sin());
        let half_width = rng.uniform(0.5 * k..2.5 * k);
        let value = rng.uniform(0.0..255.0);
        let inside = move |x: f64, y: f64| (-s * (x - x0) + c * (y - y0)).abs() < half_width;
        fill(&mut px, &inside, value);
    }
    // Marker-like clusters: black squares on a white patch.
    for _ in 0..rng.int(1..4) {
        let (x0, y0) = (
            rng.uniform(0.0..wf - 40.0 * k),
            rng.uniform(0.0..hf - 40.0 * k),
        );
        let side = rng.uniform(20.0 * k..60.0 * k);
        fill(
            &mut px,
            &|x, y| (x0..x0 + side).contains(&x) && (y0..y0 + side).contains(&y),
            240.0,
        );
        for _ in 0..rng.int(3..10) {
            let bx = x0 + rng.uniform(0.0..side * 0.8);
            let by = y0 + rng.uniform(0.0..side * 0.8);
            let bs = rng.uniform(2.0 * k..side * 0.3);
            fill(
                &mut px,
                &|x, y| (bx..bx + bs).contains(&x) && (by..by + bs).contains(&y),
                15.0,
            );
        }
    }
    px
}

/// Side of the marker texture to render `pose` with: about twice as fine as the marker
/// appears, so bilinear sampling does not alias; 32 to 600 px.
pub fn texture_side_px(pose: &Pose) -> u32 {
    let scale = pose.plane_to_px.column(0).xy().norm() / pose.plane_to_px[(2, 2)];
    ((2.0 * scale * MARKER_SIDE_M).ceil() as u32).clamp(32, 600)
}

/// A frame: `background` (from [`background`] for this camera), the plate with the marker if
/// `pose` is given (`texture` = `generate(texture_side_px(pose))`, passed in so that a sequence
/// can reuse it), sampled 2x2 per pixel, plus sensor noise (uniform ±6 grey levels).
pub fn render(
    rng: &mut impl Draw,
    camera: &Camera,
    background: &[f64],
    pose: Option<(&Pose, &GrayImage)>,
) -> GrayImage {
    let (w, h) = (camera.width_px as usize, camera.height_px as usize);
    let mut px = background.to_vec();
    px.resize(w * h, 0.0);
    if let Some((pose, texture)) = pose {
        let texture_px = f64::from(texture.width());
        if let Some(to_plane) = pose.plane_to_px.try_inverse() {
            let (xs, ys) = plate_span(pose, w, h);
            for y in ys {
                for x in xs.clone() {
                    let mut sum = 0.0;
                    let mut on_plate = 0;
                    for (ox, oy) in [(-0.25, -0.25), (0.25, -0.25), (-0.25, 0.25), (0.25, 0.25)] {
                        let q = to_plane * Vector3::new(x as f64 + ox, y as f64 + oy, 1.0);
                        if q.z <= 0.0 {
                            continue;
                        }
                        let (xm, ym) = (q.x / q.z, q.y / q.z);
                        if xm.abs() <= MARKER_SIDE_M / 2.0 && ym.abs() <= MARKER_SIDE_M / 2.0 {
                            sum += bilinear(texture, plane_to_texture(xm, ym, texture_px));
                            on_plate += 1;
                        } else if xm.abs() <= PLATE_M[0] / 2.0 && ym.abs() <= PLATE_M[1] / 2.0 {
                            sum += PLATE_GREY;
                            on_plate += 1;
                        }
                    }
                    if on_plate > 0 {
                        let i = y * w + x;
                        px[i] = (sum + f64::from(4 - on_plate) * px[i]) / 4.0;
                    }
                }
            }
        }
    }
    let noise: Vec<f64> = (0..w * h).map(|_| rng.uniform(-6.0..6.0)).collect();
    GrayImage::from_fn(camera.width_px, camera.height_px, |x, y| {
        let i = y as usize * w + x as usize;
        Luma([(px[i] + noise[i]).round().clamp(0.0, 255.0) as u8])
    })
}

/// The pixel columns and rows that the plate can touch (the whole frame if a plate corner is
/// behind the camera).
fn plate_span(pose: &Pose, w: usize, h: usize) -> (Range<usize>, Range<usize>) {
    let (a, b) = (PLATE_M[0] / 2.0, PLATE_M[1] / 2.0);
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    for [x, y] in [[-a, -b], [a, -b], [a, b], [-a, b]] {
        let q = pose.plane_to_px * Vector3::new(x, y, 1.0);
        if q.z <= 0.0 {
            return (0..w, 0..h);
        }
        for (i, v) in [q.x / q.z, q.y / q.z].into_iter().enumerate() {
            lo[i] = lo[i].min(v);
            hi[i] = hi[i].max(v);
        }
    }
    let span = |lo: f64, hi: f64, n: usize| {
        let start = (lo - 1.0).floor().clamp(0.0, n as f64) as usize;
        let end = (hi + 2.0).ceil().clamp(0.0, n as f64) as usize;
        start..end.max(start)
    };
    (span(lo[0], hi[0], w), span(lo[1], hi[1], h))
}

/// A frame with a fresh background: the ground, and the plate with the marker if `pose` is
/// given, plus sensor noise.
pub fn frame(rng: &mut impl Draw, camera: &Camera, pose: Option<&Pose>) -> GrayImage {
    let ground = background(rng, camera);
    let texture = pose.map(|p| generate(texture_side_px(p)));
    render(rng, camera, &ground, pose.zip(texture.as_ref()))
}

/// Two consecutive views of the marker over the same ground (the tracking tests' and the
/// `detection` benchmark's): the second view's pose and both frames.
pub struct Pair {
    pub second: Pose,
    pub frames: [GrayImage; 2],
}

/// A [`Pair`]: the marker `size_px` wide, rotated and tilted at random (tilt up to `tilt_deg`),
/// then moved by `step_px` in a random direction, `grow` times as wide and turned by
/// `turn_deg`.
#[allow(clippy::too_many_arguments)] // a motion, spelled out
pub fn pair(
    rng: &mut impl Draw,
    camera: &Camera,
    size_px: f64,
    tilt_deg: f64,
    step_px: f64,
    grow: f64,
    turn_deg: f64,
) -> Pair {
    let (w, h) = (f64::from(camera.width_px), f64::from(camera.height_px));
    let yaw = rng.uniform(0.0..360.0);
    let tilt = if tilt_deg > 0.0 {
        rng.uniform(0.0..tilt_deg)
    } else {
        0.0
    };
    let axis = rng.uniform(0.0..std::f64::consts::TAU);
    let half = (0.4 * size_px * grow.max(1.0) + step_px).min(w.min(h) / 2.0 - 2.0);
    let c = [rng.uniform(half..w - half), rng.uniform(half..h - half)];
    let dir = rng.uniform(0.0..std::f64::consts::TAU);
    let c2 = [c[0] + step_px * dir.cos(), c[1] + step_px * dir.sin()];
    let first = pose_at(camera, size_px, yaw, tilt, axis, c);
    let second = pose_at(camera, size_px * grow, yaw + turn_deg, tilt, axis, c2);
    let ground = background(rng, camera);
    let mut view = |p: &Pose| {
        let texture = generate(texture_side_px(p));
        render(rng, camera, &ground, Some((p, &texture)))
    };
    let frames = [view(&first), view(&second)];
    Pair { second, frames }
}

/// Centre error of a detection against the truth, pixels (infinite if none).
pub fn center_error_px(d: Option<&Detection>, pose: &Pose) -> f64 {
    d.map_or(f64::INFINITY, |d| {
        (f64::from(d.center_px[0]) - pose.center_px[0])
            .hypot(f64::from(d.center_px[1]) - pose.center_px[1])
    })
}

/// Frame `i` of a synthetic landing of `n` frames: the marker grows geometrically from
/// `first_px` to `last_px` wide, turns 0.3° a frame, and drifts on a slow Lissajous path about
/// the frame centre (periods of 300 and 400 frames, amplitude shrinking as the marker grows, at
/// most about 4.5 px a frame at 640 px width); the camera is tilted by 2° to 10° about a
/// slowly turning axis. Deterministic.
pub fn landing_pose(camera: &Camera, i: usize, n: usize, first_px: f64, last_px: f64) -> Pose {
    let t = i as f64 / (n.max(2) - 1) as f64;
    let size_px = first_px * (last_px / first_px).powf(t);
    let (w, h) = (f64::from(camera.width_px), f64::from(camera.height_px));
    let (ax, ay) = (
        (0.35 * w - 0.5 * size_px).max(0.0),
        (0.35 * h - 0.5 * size_px).max(0.0),
    );
    let phase = i as f64 * std::f64::consts::TAU;
    let center = [
        w / 2.0 - 0.5 + ax * (phase / 300.0).sin(),
        h / 2.0 - 0.5 + ay * (phase / 400.0 + 1.0).sin(),
    ];
    let yaw_deg = 20.0 + 0.3 * i as f64;
    let tilt_deg = 6.0 + 4.0 * (i as f64 / 40.0).sin();
    pose_at(camera, size_px, yaw_deg, tilt_deg, 0.01 * i as f64, center)
}

/// The tests' generators draw through this.
#[cfg(test)]
impl Draw for rand_chacha::ChaCha8Rng {
    fn uniform(&mut self, range: Range<f64>) -> f64 {
        rand::Rng::random_range(self, range)
    }
    fn int(&mut self, range: Range<i32>) -> i32 {
        rand::Rng::random_range(self, range)
    }
    fn chance(&mut self, p: f64) -> bool {
        rand::Rng::random_bool(self, p)
    }
}

/// The template of the shipped marker, built once for all tests.
#[cfg(test)]
pub(crate) fn template() -> &'static super::MarkerTemplate {
    static T: std::sync::OnceLock<super::MarkerTemplate> = std::sync::OnceLock::new();
    T.get_or_init(|| {
        super::MarkerTemplate::from_image(&generate(600), MARKER_SIDE_M).expect("marker template")
    })
}
