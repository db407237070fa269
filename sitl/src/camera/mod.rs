//! The UAV's downward camera: a pinhole rigidly fixed at the centre of mass, looking along the
//! body's down axis (+z FRD), image "up" the body's forward (+x) and image right the body's
//! right (+y); it tilts with the attitude. It sees a textured ground (procedural, tiling every
//! 40.96 m), the UGV as a box of its footprint and plate height (sides shaded by Lambert's law
//! under a fixed sun, tyres dark, a hard shadow on the ground), the mid-grey top plate with the
//! marker, and a bright sky above the horizon; not the UAV's own shadow. Then the sensor: box
//! blur, exposure gain, Gaussian noise, 8 bits. Pure: the image depends on the parameters, the
//! seed, the scene and (with noise) how many frames were rendered before, nothing else.
//!
//! Pixel (u, v) is column u from the left, row v from the top; its centre is (u + 0.5, v + 0.5)
//! and the principal point is the image centre (width / 2, height / 2). Pixels are square; the
//! focal length is `width / 2 / tan(fov / 2)`.
//!
//! A real lens ([`Camera::with_lens`], an OpenCV / ROS calibration: [`lvs::lens`]) replaces the
//! pinhole: every pixel's ray comes from a table built once from the calibration, and the
//! frame is rendered ray by ray (no spans, no partial frames), with the lens's own projection
//! in [`Camera::project`]. The motion blur keeps the pinhole's flow at the lens's focal length.
//!
//! Speed: the ray of pixel (u, v) is linear in u and v, so each row walks it incrementally; a
//! ray is intersected with the UGV's box (and its shadow tested) only inside the projected
//! bounding rectangle of the box and its shadow, eight rays at a time (`lanes`), and otherwise
//! with the ground plane. Along a row the ground point is computed exactly every few pixels and
//! stepped linearly in between (in fixed point, within 0.1 texel of the exact point); the
//! ground texture is sampled at the
//! mip level of the pixel's footprint (no aliasing shimmer at altitude, cache-friendly), and
//! bilinearly when magnified (low above the ground), so texels never show as blocks.

mod lanes;
mod sensor;
mod texture;
pub mod views;

use std::ops::Range;
use std::sync::Arc;

use image::GrayImage;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use thiserror::Error;

use crate::world::{EpisodeSpec, UgvParams, UgvState, World};
use lvs::lens::Calibration;
use texture::{ClampMips, MipAtlas};

pub use texture::{GROUND_TEXEL_M, GROUND_TEXTURE_PX};

/// Largest image side, pixels: what the frame stream carries.
pub const MAX_SIDE_PX: u32 = mavwire::lvsf::MAX_DIMENSION_PX as u32;
/// Largest box-blur radius, pixels.
pub const MAX_BLUR_RADIUS_PX: u32 = 64;

/// Azimuth of the sun, degrees clockwise from north (south-east).
pub const SUN_AZIMUTH_DEG: f64 = 135.0;
/// Elevation of the sun above the horizon, degrees.
pub const SUN_ELEVATION_DEG: f64 = 50.0;
/// Share of a surface's brightness that comes from the sky rather than the sun.
const AMBIENT: f64 = 0.35;
/// Gray of the sky, above the horizon.
const SKY_GRAY: u8 = 235;
/// Gray of the UGV's top plate (and of every horizontal surface's albedo scale).
const PLATE_GRAY: u8 = 128;
/// Gray the UGV's painted body would have lit like the ground.
const BODY_GRAY: f64 = 165.0;
/// Gray its tyres would have lit like the ground.
const TYRE_GRAY: f64 = 35.0;
/// Height of the dark tyre band along the UGV's sides, m.
const TYRE_HEIGHT_M: f64 = 0.22;
/// Longest and shortest run of ground pixels between exactly computed ground points.
const MAX_SPAN_PX: usize = 32;
const MIN_SPAN_PX: usize = 4;
/// How far the linear steps along a span may stray from the perspective-correct ground point,
/// texels of the span's mip level.
const MAX_CHORD_ERROR_TEXELS: f32 = 0.1;
/// Fraction bits of the fixed-point ground texel coordinates.
const FIXED_BITS: u32 = 16;
const FIXED_ONE: f32 = (1u32 << FIXED_BITS) as f32;

/// A ray's ground point: level-0 texel coordinates (north = row, east = column) in 16.16 fixed
/// point, wrapping modulo 65,536 texels (a multiple of the texture side), and the mip level of
/// the pixel's footprint.
#[derive(Debug, Clone, Copy)]
struct GroundPoint {
    north_fx: u32,
    east_fx: u32,
    level: u32,
    /// The down component of the ray (its length along the camera axis is 1).
    down: f32,
}

/// The arithmetic of a ray's ground point, without a branch: [`GroundPoint::new`] finishes it.
#[derive(Debug, Clone, Copy, Default)]
struct GroundFootprint {
    /// Level-0 texel coordinates from the camera's whole texel, times [`FIXED_ONE`].
    north_fixed: f32,
    east_fixed: f32,
    /// Binary exponent of the pixel's footprint on the ground, squared, texels.
    exponent: i32,
}

/// The [`GroundFootprint`] of NED ray `d` (meaningful only below the horizon, `d[2] > 0`).
#[inline(always)]
fn ground_footprint(s: &FrameSetup, d: &V3) -> GroundFootprint {
    let inv = 1.0 / d[2];
    let north = s.frac_north + s.height_texels * d[0] * inv;
    let east = s.frac_east + s.height_texels * d[1] * inv;
    // The footprint of the pixel on the ground along its long axis, in texels, is
    // height |d| / (f dz^2); its square's binary exponent halved (rounded) is the level.
    let inv2 = inv * inv;
    let footprint2 = s.footprint_scale2 * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) * inv2 * inv2;
    GroundFootprint {
        north_fixed: north * FIXED_ONE,
        east_fixed: east * FIXED_ONE,
        exponent: ((footprint2.to_bits() >> 23) & 0xFF) as i32 - 127,
    }
}

impl GroundPoint {
    /// The ground point of footprint `f` of a ray whose down component is `down`.
    #[inline(always)]
    fn new(s: &FrameSetup, f: &GroundFootprint, down: f32) -> Self {
        let fixed = |x: f32, whole: u32| (x as i64 as u32).wrapping_add(whole << FIXED_BITS);
        Self {
            north_fx: fixed(f.north_fixed, s.int_north),
            east_fx: fixed(f.east_fixed, s.int_east),
            level: ((f.exponent + 1) >> 1).clamp(0, s.max_level) as u32,
            down,
        }
    }
}

/// The camera and its sensor. Every field is documented with its default.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CameraParams {
    /// Image width, pixels (default 640: chosen by measurement, the smallest of the measured
    /// resolutions at which the LVS finds the marker up to 4 m; see the README and the
    /// `lvs_resolution` benchmark).
    pub width_px: u32,
    /// Image height, pixels (default 480).
    pub height_px: u32,
    /// Horizontal field of view, degrees (default 120, the paper's wide-angle FPV camera).
    pub fov_deg: f64,
    /// Frames per second of simulated time (default 30).
    pub rate_hz: f64,
    /// Standard deviation of the Gaussian sensor noise, gray levels (default 0: none).
    pub noise_std: f64,
    /// Box-blur radius, pixels (default 0: sharp).
    pub blur_radius_px: u32,
    /// Exposure gain applied to the scene's gray levels before the noise (default 1).
    pub exposure_gain: f64,
}

impl Default for CameraParams {
    fn default() -> Self {
        Self {
            width_px: 640,
            height_px: 480,
            fov_deg: 120.0,
            rate_hz: 30.0,
            noise_std: 0.0,
            blur_radius_px: 0,
            exposure_gain: 1.0,
        }
    }
}

/// Camera parameters or a marker the camera cannot work with.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum CameraError {
    #[error("image size {width_px}x{height_px} is outside 1..={MAX_SIDE_PX} pixels per side")]
    Size { width_px: u32, height_px: u32 },
    #[error("horizontal field of view {0} deg is outside (0, 175]")]
    FieldOfView(f64),
    #[error("frame rate {0} Hz is not a positive number")]
    Rate(f64),
    #[error("noise standard deviation {0} is not a number >= 0")]
    Noise(f64),
    #[error("blur radius {0} px is above {MAX_BLUR_RADIUS_PX}")]
    Blur(u32),
    #[error("exposure gain {0} is outside (0, 64]")]
    Gain(f64),
    #[error("the marker image is empty")]
    EmptyMarker,
    #[error("marker side {0} m is not a positive number")]
    MarkerSide(f64),
    #[error(
        "the lens's calibration is for {calibrated_px:?} px frames, the camera makes {camera_px:?}"
    )]
    LensSize {
        calibrated_px: (u32, u32),
        camera_px: (u32, u32),
    },
}

impl CameraParams {
    /// Checks every field's range.
    pub fn validate(&self) -> Result<(), CameraError> {
        let side_ok = |s: u32| (1..=MAX_SIDE_PX).contains(&s);
        if !side_ok(self.width_px) || !side_ok(self.height_px) {
            return Err(CameraError::Size {
                width_px: self.width_px,
                height_px: self.height_px,
            });
        }
        if !(self.fov_deg > 0.0 && self.fov_deg <= 175.0) {
            return Err(CameraError::FieldOfView(self.fov_deg));
        }
        if !(self.rate_hz.is_finite() && self.rate_hz > 0.0) {
            return Err(CameraError::Rate(self.rate_hz));
        }
        if !(self.noise_std.is_finite() && self.noise_std >= 0.0) {
            return Err(CameraError::Noise(self.noise_std));
        }
        if self.blur_radius_px > MAX_BLUR_RADIUS_PX {
            return Err(CameraError::Blur(self.blur_radius_px));
        }
        if !(self.exposure_gain > 0.0 && self.exposure_gain <= 64.0) {
            return Err(CameraError::Gain(self.exposure_gain));
        }
        Ok(())
    }

    /// Focal length, pixels.
    pub fn focal_length_px(&self) -> f64 {
        self.pinhole().focal_length_px()
    }

    /// The intrinsics the LVS's consumers see the frames through.
    pub fn pinhole(&self) -> lvs::track::Pinhole {
        lvs::track::Pinhole {
            width_px: self.width_px,
            height_px: self.height_px,
            fov_deg: self.fov_deg,
        }
    }
}

/// What the camera looks at: its pose and the UGV's.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scene {
    /// The camera's (the UAV's centre of mass) position, local NED, m.
    pub camera_position_ned_m: Vector3<f64>,
    /// The UAV's attitude, body FRD to NED.
    pub attitude: UnitQuaternion<f64>,
    /// The UAV's body rates about the FRD axes, rad/s (the motion blur's cause).
    pub body_rates_frd_rad_s: Vector3<f64>,
    /// The UGV's pose.
    pub ugv: UgvState,
    /// The UGV's geometry, with the marker's place on the plate.
    pub ugv_params: UgvParams,
    /// The light on the scene.
    pub light: Light,
}

/// The light of a scenario, on top of the camera's own exposure and noise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Light {
    /// The scene's brightness, a factor on the camera's exposure gain (1: daylight).
    pub gain: f64,
    /// Gaussian sensor noise the low light adds to the camera's own, gray levels (the two add
    /// in variance).
    pub noise_std: f64,
    /// The exposure time the light asks of the camera, s (0: instantaneous). The UAV's body
    /// rates move the image during it: motion blur.
    pub exposure_s: f64,
}

impl Light {
    /// The light of `spec`.
    pub fn of(spec: &EpisodeSpec) -> Self {
        Self {
            gain: spec.light_gain,
            noise_std: spec.sensor_noise_std,
            exposure_s: spec.exposure_s,
        }
    }

    /// Whether each pixel under this light depends on the scene at that pixel alone: no noise
    /// (drawn row by row), no exposure to smear neighbours into it.
    fn is_pixelwise(&self) -> bool {
        self.noise_std == 0.0 && self.exposure_s == 0.0
    }
}

impl Default for Light {
    fn default() -> Self {
        Self {
            gain: 1.0,
            noise_std: 0.0,
            exposure_s: 0.0,
        }
    }
}

impl Scene {
    /// The scene of the world's true state.
    pub fn of(world: &World) -> Self {
        Self {
            camera_position_ned_m: world.uav().position_ned_m,
            attitude: world.uav().attitude,
            body_rates_frd_rad_s: world.uav().angular_velocity_frd_rad_s,
            ugv: *world.ugv(),
            ugv_params: *world.ugv_params(),
            light: Light::of(world.spec()),
        }
    }
}

/// The simulated downward camera; see the [module docs](self).
#[derive(Debug, Clone)]
pub struct Camera {
    params: CameraParams,
    /// The textures, shared by the clones of a camera (6 MB and 2 MB: read-only, and one copy
    /// per env of a batch would not fit the caches).
    ground: Arc<MipAtlas>,
    marker: Arc<ClampMips>,
    marker_side_m: f64,
    noise: sensor::Noise,
    blur_scratch: Vec<u32>,
    motion_scratch: Vec<u8>,
    /// A real lens instead of the pinhole (shared by clones: its table is read-only).
    lens: Option<Arc<Lens>>,
}

/// A real lens: its calibration (whose fx is the footprint's and the motion blur's focal
/// length) and every pixel's ray.
#[derive(Debug)]
struct Lens {
    calibration: Calibration,
    /// The body-frame ray of each pixel centre, row by row, scaled so that the pinhole's
    /// footprint formula (`ground_point`) gives the pixel's own: the unit ray divided by the
    /// focal length times the pixel's angular size.
    rays_body: Vec<V3>,
}

type V3 = [f32; 3];

fn v3(v: &Vector3<f64>) -> V3 {
    [v.x as f32, v.y as f32, v.z as f32]
}

#[inline(always)]
fn along(base: &V3, step: &V3, k: f32) -> V3 {
    [
        base[0] + step[0] * k,
        base[1] + step[1] * k,
        base[2] + step[2] * k,
    ]
}

/// Everything fixed during one frame, in f32 for the per-pixel work.
struct FrameSetup {
    /// Ray of pixel (0, 0) and its change per column and per row, NED.
    ray0: V3,
    ray_du: V3,
    ray_dv: V3,
    /// The same rays in the UGV's frame (forward, right, down from its centre on the ground).
    ugv_ray0: V3,
    ugv_du: V3,
    ugv_dv: V3,
    /// The camera in the UGV's frame, m.
    ugv_origin: V3,
    /// Columns and rows whose rays may hit the UGV: [u0, u1) x [v0, v1).
    ugv_columns: (usize, usize),
    ugv_rows: (usize, usize),
    half_length_m: f32,
    half_width_m: f32,
    plate_height_m: f32,
    /// Whether the camera is above the ground at all.
    ground_visible: bool,
    /// Height above ground times texels per metre.
    height_texels: f32,
    /// Sub-texel part of the camera's ground position (north, east), texels.
    frac_north: f32,
    frac_east: f32,
    /// Whole-texel part, modulo the texture side.
    int_north: u32,
    int_east: u32,
    /// (height_texels / focal length)^2: scales a ray's footprint to texels.
    footprint_scale2: f32,
    /// Whether a pixel straight below covers less than a ground texel: level 0 is then sampled
    /// bilinearly, not as blocks.
    magnified: bool,
    /// The coarsest ground mip level (1x1).
    max_level: i32,
    /// Marker centre on the plate (forward, right), m, 1 / its side, and its mip level.
    marker_forward_m: f32,
    marker_right_m: f32,
    inv_marker_side: f32,
    marker_level: usize,
    /// Shades of the UGV's sides facing +x (front), -x, +y (right), -y: body and tyres.
    body: [u8; 4],
    tyre: [u8; 4],
    /// The reciprocals of the components of the unit vector toward the sun in the UGV's
    /// frame (the shadow's ray, the same for every pixel).
    inv_toward_sun_ugv: V3,
    /// The attitude's rotation, body to NED, by rows (for a lens's rays).
    body_to_ned: [V3; 3],
    /// NED to the UGV's frame: the cosine and sine of its heading.
    ugv_cos_sin: (f32, f32),
    /// Brightness of the ground in the UGV's shadow relative to the sunlit ground, x 256.
    shadow_256: u32,
}

impl FrameSetup {
    /// Body-frame ray `ray` in NED and in the UGV's frame.
    #[inline(always)]
    fn ned_and_ugv(&self, ray: &V3) -> (V3, V3) {
        let dot = |row: &V3| row[0] * ray[0] + row[1] * ray[1] + row[2] * ray[2];
        let d = self.body_to_ned.each_ref().map(dot);
        let (cos, sin) = self.ugv_cos_sin;
        (d, [cos * d[0] + sin * d[1], -sin * d[0] + cos * d[1], d[2]])
    }
}

/// Brightness of a surface with normal `n` (NED) relative to a horizontal one, by Lambert's law
/// with the fixed sun plus ambient light.
fn lambert_relative(n: &Vector3<f64>) -> f64 {
    let light = |cos: f64| AMBIENT + (1.0 - AMBIENT) * cos.max(0.0);
    light(n.dot(&toward_sun_ned())) / light(SUN_ELEVATION_DEG.to_radians().sin())
}

/// Unit vector toward the sun, NED.
fn toward_sun_ned() -> Vector3<f64> {
    let (az, el) = (SUN_AZIMUTH_DEG.to_radians(), SUN_ELEVATION_DEG.to_radians());
    Vector3::new(el.cos() * az.cos(), el.cos() * az.sin(), -el.sin())
}

impl Camera {
    /// A camera with `params`, showing `marker` (any size; its top row toward the UGV's front)
    /// as a square of `marker_side_m` on the top plate; `seed` picks the ground texture and the
    /// sensor noise.
    pub fn new(
        params: CameraParams,
        marker: GrayImage,
        marker_side_m: f64,
        seed: u64,
    ) -> Result<Self, CameraError> {
        params.validate()?;
        if marker.width() == 0 || marker.height() == 0 {
            return Err(CameraError::EmptyMarker);
        }
        if !(marker_side_m.is_finite() && marker_side_m > 0.0) {
            return Err(CameraError::MarkerSide(marker_side_m));
        }
        Ok(Self {
            params,
            ground: Arc::new(MipAtlas::new(
                texture::ground_texture(seed),
                GROUND_TEXTURE_PX,
            )),
            marker: Arc::new(ClampMips::new(&marker)),
            marker_side_m,
            noise: sensor::Noise::new(seed),
            blur_scratch: Vec::new(),
            motion_scratch: Vec::new(),
            lens: None,
        })
    }

    /// The camera rendering through a real lens: `calibration`'s image size must be the
    /// camera's; its field of view replaces `fov_deg`.
    pub fn with_lens(self, calibration: Calibration) -> Result<Self, CameraError> {
        let (w, h) = (self.params.width_px, self.params.height_px);
        if (calibration.width_px, calibration.height_px) != (w, h) {
            return Err(CameraError::LensSize {
                calibrated_px: (calibration.width_px, calibration.height_px),
                camera_px: (w, h),
            });
        }
        let f = calibration.fx_px;
        // The rays of the pixel centres and of one more column and row, for each pixel's
        // angular size against its right and lower neighbours.
        let stride = w as usize + 1;
        let grid: Vec<Vector3<f64>> = (0..=h)
            .flat_map(|v| (0..=w).map(move |u| [f64::from(u), f64::from(v)]))
            .map(|pixel| calibration.unproject(pixel))
            .collect();
        let mut rays_body = Vec::with_capacity((w * h) as usize);
        for v in 0..h as usize {
            for u in 0..w as usize {
                let ray = &grid[v * stride + u];
                let size = ray
                    .angle(&grid[v * stride + u + 1])
                    .max(ray.angle(&grid[(v + 1) * stride + u]));
                // Camera frame (right, down, axis) to body (forward, right, down).
                let body = Vector3::new(-ray.y, ray.x, ray.z) / (f * size);
                rays_body.push(v3(&body));
            }
        }
        Ok(Self {
            lens: Some(Arc::new(Lens {
                calibration,
                rays_body,
            })),
            ..self
        })
    }

    /// The calibration of the camera's lens, if it has one.
    pub fn lens(&self) -> Option<&Calibration> {
        self.lens.as_deref().map(|l| &l.calibration)
    }

    /// The focal length the frame is rendered at, pixels: the lens's or the pinhole's.
    fn focal_length_px(&self) -> f64 {
        self.lens
            .as_deref()
            .map_or(self.params.focal_length_px(), |l| l.calibration.fx_px)
    }

    /// Side of the marker on the plate, m.
    pub fn marker_side_m(&self) -> f64 {
        self.marker_side_m
    }

    /// The parameters.
    pub fn params(&self) -> &CameraParams {
        &self.params
    }

    /// Renders the world's true state into `out` (reallocated only if its size differs).
    pub fn render(&mut self, world: &World, out: &mut GrayImage) {
        self.render_scene(&Scene::of(world), out);
    }

    /// Where a point appears: continuous pixel coordinates (u right, v down; pixel (0, 0)
    /// spans [0, 1) x [0, 1)), or None behind the camera. May lie outside the image.
    pub fn project(&self, scene: &Scene, point_ned_m: &Vector3<f64>) -> Option<(f64, f64)> {
        let body = scene
            .attitude
            .inverse_transform_vector(&(point_ned_m - scene.camera_position_ned_m));
        if let Some(lens) = &self.lens {
            let [u, v] = lens
                .calibration
                .project(&Vector3::new(body.y, -body.x, body.z))?;
            return Some((u + 0.5, v + 0.5));
        }
        if body.z <= 1e-9 {
            return None;
        }
        let f = self.params.focal_length_px();
        Some((
            0.5 * f64::from(self.params.width_px) + f * body.y / body.z,
            0.5 * f64::from(self.params.height_px) - f * body.x / body.z,
        ))
    }

    /// Renders `scene` into `out` (reallocated only if its size differs).
    pub fn render_scene(&mut self, scene: &Scene, out: &mut GrayImage) {
        let (w, h) = (self.params.width_px, self.params.height_px);
        if out.dimensions() != (w, h) {
            *out = GrayImage::new(w, h);
        }
        let setup = self.setup(scene);
        let width = w as usize;
        let pixels: &mut [u8] = out;
        if let Some(lens) = &self.lens {
            let mut rays = lanes::Rays::default();
            for (chunk, body) in pixels
                .chunks_mut(lanes::LANES)
                .zip(lens.rays_body.chunks(lanes::LANES))
            {
                for (i, ray) in body.iter().enumerate() {
                    let (d, e) = setup.ned_and_ugv(ray);
                    rays.set(i, &d, &e);
                }
                self.grays(&setup, &rays, chunk);
            }
        } else {
            for (v, row) in pixels.chunks_exact_mut(width).enumerate() {
                self.render_row(&setup, v, row, 0..width);
            }
        }
        self.blur_motion(scene, pixels);
        let p = &self.params;
        sensor::box_blur(
            pixels,
            width,
            h as usize,
            p.blur_radius_px as usize,
            &mut self.blur_scratch,
        );
        sensor::expose(
            pixels,
            width,
            (p.exposure_gain * scene.light.gain) as f32,
            p.noise_std.hypot(scene.light.noise_std) as f32,
            &mut self.noise,
        );
    }

    /// The motion blur of the body rates during the exposure: the rotational flow of a
    /// pinhole camera. With X = x/z, Y = y/z the body ray of a pixel (u = cx + f Y,
    /// v = cy - f X), a world point seen from a body turning at w moves at
    /// u' = f (w_x (1 + Y^2) - w_y X Y - w_z X) and v' = f (w_y (1 + X^2) - w_x X Y - w_z Y):
    /// a roll shifts the image along u, a pitch along v, a yaw turns it about the centre, each
    /// more towards the edges of a wide lens.
    fn blur_motion(&mut self, scene: &Scene, pixels: &mut [u8]) {
        let w = scene.body_rates_frd_rad_s * scene.light.exposure_s;
        if w == Vector3::zeros() {
            return;
        }
        let p = &self.params;
        let f = self.focal_length_px();
        let (cx, cy) = (0.5 * f64::from(p.width_px), 0.5 * f64::from(p.height_px));
        let smear = |u: usize, v: usize| {
            let big_y = (u as f64 + 0.5 - cx) / f;
            let big_x = -(v as f64 + 0.5 - cy) / f;
            (
                f * (w.x * (1.0 + big_y * big_y) - w.y * big_x * big_y - w.z * big_x),
                f * (w.y * (1.0 + big_x * big_x) - w.x * big_x * big_y - w.z * big_y),
            )
        };
        let (width, height) = (p.width_px as usize, p.height_px as usize);
        sensor::motion_blur(pixels, width, height, smear, &mut self.motion_scratch);
    }

    /// Whether [`Camera::render_region`] can render part of the world's frame: each pixel
    /// then depends on the scene alone (no sensor noise, the camera's or the light's, whose
    /// draws run row by row; no blur, the optics' or the motion's, which mixes neighbours).
    pub fn renders_regions(&self, world: &World) -> bool {
        self.lens.is_none()
            && self.params.noise_std == 0.0
            && self.params.blur_radius_px == 0
            && Light::of(world.spec()).is_pixelwise()
    }

    /// Renders the pixels `[x0, y0, x1, y1)` of the world's frame into `out` (of the camera's
    /// size; a whole frame is rendered, as [`Camera::render`], if it is not or if the camera
    /// cannot render regions): each the value the whole frame's render gives it, bit for bit.
    /// Pixels outside the region may be rendered too; the others keep what `out` held.
    pub fn render_region(&mut self, world: &World, out: &mut GrayImage, region: [u32; 4]) {
        let (w, h) = (self.params.width_px, self.params.height_px);
        if out.dimensions() != (w, h) || !self.renders_regions(world) {
            return self.render(world, out);
        }
        let scene = Scene::of(world);
        let setup = self.setup(&scene);
        let width = w as usize;
        let [x0, y0, x1, y1] = region.map(|v| v as usize);
        let (x1, y1) = (x1.min(width), y1.min(h as usize));
        if x0 >= x1 || y0 >= y1 {
            return;
        }
        let gain = (self.params.exposure_gain * scene.light.gain) as f32;
        let pixels: &mut [u8] = out;
        for (v, row) in pixels.chunks_exact_mut(width).enumerate().take(y1).skip(y0) {
            self.render_row(&setup, v, row, x0..x1);
            sensor::expose(&mut row[x0..x1], x1 - x0, gain, 0.0, &mut self.noise);
        }
    }

    fn setup(&self, scene: &Scene) -> FrameSetup {
        let p = &self.params;
        let (w, h) = (f64::from(p.width_px), f64::from(p.height_px));
        let f = self.focal_length_px();
        let r: Matrix3<f64> = *scene.attitude.to_rotation_matrix().matrix();
        // Body ray of pixel centre (x, y): ((cy - y) / f, (x - cx) / f, 1).
        let ray_du_body = Vector3::new(0.0, 1.0 / f, 0.0);
        let ray_dv_body = Vector3::new(-1.0 / f, 0.0, 0.0);
        let ray0_body = Vector3::new((0.5 * h - 0.5) / f, (0.5 - 0.5 * w) / f, 1.0);
        let (ray0, ray_du, ray_dv) = (r * ray0_body, r * ray_du_body, r * ray_dv_body);

        let ugv = &scene.ugv;
        let (sin, cos) = ugv.heading_rad.sin_cos();
        let to_ugv =
            |d: &Vector3<f64>| Vector3::new(cos * d.x + sin * d.y, -sin * d.x + cos * d.y, d.z);
        let origin = &scene.camera_position_ned_m;
        let ugv_origin = to_ugv(&(origin - ugv.position_ned_m));
        let up = &scene.ugv_params;

        // The projected bounding rectangle of the UGV's box and its shadow on the ground, one
        // pixel of margin; nothing if they lie outside the view pyramid, and the whole image if
        // a corner is behind the camera.
        let sun = toward_sun_ned();
        let shadow_offset = -sun * (up.plate_height_m / -sun.z);
        let corners: Vec<Vector3<f64>> = (0..12)
            .map(|corner| {
                let forward = if corner & 1 == 0 { -0.5 } else { 0.5 } * up.length_m;
                let right = if corner & 2 == 0 { -0.5 } else { 0.5 } * up.width_m;
                match corner >> 2 {
                    0 => ugv.point_ned_m(forward, right, 0.0),
                    1 => ugv.point_ned_m(forward, right, -up.plate_height_m),
                    _ => ugv.point_ned_m(forward, right, -up.plate_height_m) + shadow_offset,
                }
            })
            .collect();
        // Outside the view pyramid if every corner is beyond one of its four side planes
        // (u >= 0, u <= width, v >= 0, v <= height, through the camera centre).
        let (cx, cy) = (0.5 * w, 0.5 * h);
        let body: Vec<Vector3<f64>> = corners
            .iter()
            .map(|c| scene.attitude.inverse_transform_vector(&(c - origin)))
            .collect();
        let planes = [
            Vector3::new(0.0, f, cx),
            Vector3::new(0.0, -f, cx),
            Vector3::new(-f, 0.0, cy),
            Vector3::new(f, 0.0, cy),
        ];
        let out_of_view = planes.iter().any(|n| body.iter().all(|b| n.dot(b) < 0.0));
        let mut box_uv = Some((f64::MAX, f64::MAX, f64::MIN, f64::MIN));
        for corner in &corners {
            box_uv = match (box_uv, self.project(scene, corner)) {
                (Some((a, b, c, d)), Some((u, v))) => {
                    Some((a.min(u), b.min(v), c.max(u), d.max(v)))
                }
                _ => None,
            };
        }
        let clamp = |x: f64, n: f64| x.clamp(0.0, n) as usize;
        let (ugv_columns, ugv_rows) = match box_uv {
            _ if out_of_view => ((0, 0), (0, 0)),
            Some((u0, v0, u1, v1)) => (
                (clamp(u0.floor() - 1.0, w), clamp(u1.ceil() + 1.0, w)),
                (clamp(v0.floor() - 1.0, h), clamp(v1.ceil() + 1.0, h)),
            ),
            None => ((0, p.width_px as usize), (0, p.height_px as usize)),
        };

        let texels_per_m = 1.0 / GROUND_TEXEL_M;
        let height_m = -origin.z;
        let side = GROUND_TEXTURE_PX as f64;
        let (north_tex, east_tex) = (origin.x * texels_per_m, origin.y * texels_per_m);
        let height_texels = height_m * texels_per_m;

        let marker_ned_m = ugv.marker_ned_m(up);
        let marker_depth_m = scene
            .attitude
            .inverse_transform_vector(&(marker_ned_m - origin))
            .z;
        let marker_texels_per_m =
            f64::from(self.marker.levels[0].0.max(self.marker.levels[0].1) as u32)
                / self.marker_side_m;
        let marker_level = self
            .marker
            .level_for(marker_texels_per_m * marker_depth_m / f);

        let shade = |n: Vector3<f64>, gray: f64| {
            let n_ned = ugv.point_ned_m(n.x, n.y, 0.0) - ugv.position_ned_m;
            (gray * lambert_relative(&n_ned)).round().clamp(0.0, 255.0) as u8
        };
        let normals = [Vector3::x(), -Vector3::x(), Vector3::y(), -Vector3::y()];
        FrameSetup {
            ray0: v3(&ray0),
            ray_du: v3(&ray_du),
            ray_dv: v3(&ray_dv),
            ugv_ray0: v3(&to_ugv(&ray0)),
            ugv_du: v3(&to_ugv(&ray_du)),
            ugv_dv: v3(&to_ugv(&ray_dv)),
            ugv_origin: v3(&ugv_origin),
            ugv_columns,
            ugv_rows,
            half_length_m: (0.5 * up.length_m) as f32,
            half_width_m: (0.5 * up.width_m) as f32,
            plate_height_m: up.plate_height_m as f32,
            ground_visible: height_m > 0.0,
            height_texels: height_texels as f32,
            frac_north: (north_tex - north_tex.floor()) as f32,
            frac_east: (east_tex - east_tex.floor()) as f32,
            int_north: north_tex.floor().rem_euclid(side) as u32,
            int_east: east_tex.floor().rem_euclid(side) as u32,
            footprint_scale2: ((height_texels / f) * (height_texels / f)) as f32,
            magnified: height_texels < f,
            max_level: (self.ground.levels.len() - 1) as i32,
            marker_forward_m: up.marker_forward_m as f32,
            marker_right_m: up.marker_right_m as f32,
            inv_marker_side: (1.0 / self.marker_side_m) as f32,
            marker_level,
            body: normals.map(|n| shade(n, BODY_GRAY)),
            tyre: normals.map(|n| shade(n, TYRE_GRAY)),
            inv_toward_sun_ugv: v3(&to_ugv(&sun)).map(|c| 1.0 / c),
            body_to_ned: [0, 1, 2].map(|i| v3(&r.row(i).transpose())),
            ugv_cos_sin: (cos as f32, sin as f32),
            shadow_256: (256.0 * AMBIENT / (AMBIENT + (1.0 - AMBIENT) * -sun.z)).round() as u32,
        }
    }

    /// Renders row `v`: at least its pixels in `columns`, each as the whole row's render gives it
    /// (the ground's spans start where they would for the whole row).
    fn render_row(&self, s: &FrameSetup, v: usize, row: &mut [u8], columns: Range<usize>) {
        let vf = v as f32;
        let ray_row = along(&s.ray0, &s.ray_dv, vf);
        let (u0, u1) = if (s.ugv_rows.0..s.ugv_rows.1).contains(&v) {
            s.ugv_columns
        } else {
            (0, 0)
        };
        let u1 = u1.max(u0);
        self.ground_span(s, &ray_row, 0, &mut row[..u0], &columns);
        let ugv_row = along(&s.ugv_ray0, &s.ugv_dv, vf);
        let (first, end) = (u0.max(columns.start), u1.min(columns.end));
        if first < end {
            let mut rays = lanes::Rays::default();
            for (k, chunk) in row[first..end].chunks_mut(lanes::LANES).enumerate() {
                let u = first + k * lanes::LANES;
                for i in 0..lanes::LANES {
                    let uf = (u + i) as f32;
                    let (d, e) = (
                        along(&ray_row, &s.ray_du, uf),
                        along(&ugv_row, &s.ugv_du, uf),
                    );
                    rays.set(i, &d, &e);
                }
                self.grays(s, &rays, chunk);
            }
        }
        self.ground_span(s, &ray_row, u1, &mut row[u1..], &columns);
    }

    /// Renders the ground (or sky) into `pixels`, the row's pixels from column `first` on, the
    /// spans that hold a pixel of `columns`. The ground point is computed exactly at the ends
    /// of spans of up to [`MAX_SPAN_PX`] pixels and stepped linearly in between; a span is
    /// halved while the perspective could bend the line between its ends by more than
    /// [`MAX_CHORD_ERROR_TEXELS`].
    fn ground_span(
        &self,
        s: &FrameSetup,
        ray_row: &V3,
        first: usize,
        pixels: &mut [u8],
        columns: &Range<usize>,
    ) {
        let at = |u: usize| self.ground_point(s, &along(ray_row, &s.ray_du, u as f32));
        let mut start = None;
        for (k, span) in pixels.chunks_mut(MAX_SPAN_PX).enumerate() {
            let u = first + k * MAX_SPAN_PX;
            if u + span.len() <= columns.start || u >= columns.end {
                start = None;
                continue;
            }
            let end = at(u + span.len());
            let begin = start.unwrap_or_else(|| at(u));
            self.ground_fill(s, ray_row, u, span, begin, end);
            start = Some(end);
        }
    }

    /// Fills `span`, columns `u..u + span.len()` of the row, from the ground points `a` at its
    /// first column and `b` just past its last.
    fn ground_fill(
        &self,
        s: &FrameSetup,
        ray_row: &V3,
        u: usize,
        span: &mut [u8],
        a: Option<GroundPoint>,
        b: Option<GroundPoint>,
    ) {
        let (Some(a), Some(b)) = (a, b) else {
            // Near the horizon: every pixel on its own.
            for (i, p) in span.iter_mut().enumerate() {
                let ray = along(ray_row, &s.ray_du, (u + i) as f32);
                *p = self
                    .ground_point(s, &ray)
                    .map_or(SKY_GRAY, |g| self.ground_texel(s, &g));
            }
            return;
        };
        let len = span.len();
        // Coordinates and steps at the span's level: the per-pixel work is then two adds,
        // constant shifts, masks and one load.
        let level = a.level.max(b.level);
        // (Deltas at level 0 first: the coordinates wrap around at 2^32.)
        let (north0, east0) = (a.north_fx >> level, a.east_fx >> level);
        let delta_north = (b.north_fx.wrapping_sub(a.north_fx) as i32) >> level;
        let delta_east = (b.east_fx.wrapping_sub(a.east_fx) as i32) >> level;
        if len > MIN_SPAN_PX {
            // A chord of a perspective map bends by about (its length) x (relative change of
            // the ray's down component along it) / 4.
            let bend = (b.down - a.down).abs() / a.down.min(b.down);
            let extent =
                delta_north.unsigned_abs().max(delta_east.unsigned_abs()) as f32 / FIXED_ONE;
            if extent * bend > 4.0 * MAX_CHORD_ERROR_TEXELS {
                let half = len / 2;
                let mid = self.ground_point(s, &along(ray_row, &s.ray_du, (u + half) as f32));
                let (left, right) = span.split_at_mut(half);
                self.ground_fill(s, ray_row, u, left, Some(a), mid);
                self.ground_fill(s, ray_row, u + half, right, mid, Some(b));
                return;
            }
        }
        let step = |delta: i32| {
            if len.is_power_of_two() {
                (delta >> len.trailing_zeros()) as u32
            } else {
                (delta / len as i32) as u32
            }
        };
        let (step_north, step_east) = (step(delta_north), step(delta_east));
        if level == 0 && s.magnified {
            for (i, p) in span.iter_mut().enumerate() {
                let i = i as u32;
                let north = north0.wrapping_add(step_north.wrapping_mul(i));
                let east = east0.wrapping_add(step_east.wrapping_mul(i));
                *p = self.ground_bilinear(north, east);
            }
            return;
        }
        let (origin, mask) = self.ground.levels[level as usize];
        let stride_log2 = self.ground.size_log2;
        // The texel addresses first (this vectorises), then the loads.
        let mut at = [0u32; MAX_SPAN_PX];
        for (i, slot) in at.iter_mut().enumerate() {
            let i = i as u32;
            let north = north0.wrapping_add(step_north.wrapping_mul(i));
            let east = east0.wrapping_add(step_east.wrapping_mul(i));
            *slot = (((north >> FIXED_BITS) & mask) << stride_log2) | ((east >> FIXED_BITS) & mask);
        }
        let texels = &self.ground.texels[origin..];
        for (p, &i) in span.iter_mut().zip(&at) {
            *p = texels[i as usize];
        }
    }

    /// Where NED ray `d` (through a pixel centre) meets the ground, or None for the sky.
    #[inline(always)]
    fn ground_point(&self, s: &FrameSetup, d: &V3) -> Option<GroundPoint> {
        if !(d[2] > 1e-6 && s.ground_visible) {
            return None;
        }
        Some(GroundPoint::new(s, &ground_footprint(s, d), d[2]))
    }

    /// The ground's gray at a ground point: the nearest texel of its level, or bilinear between
    /// the four nearest of level 0 when the ground is magnified.
    #[inline(always)]
    fn ground_texel(&self, s: &FrameSetup, g: &GroundPoint) -> u8 {
        if g.level == 0 && s.magnified {
            return self.ground_bilinear(g.north_fx, g.east_fx);
        }
        let shift = FIXED_BITS + g.level;
        self.ground
            .texel(g.level as usize, g.north_fx >> shift, g.east_fx >> shift)
    }

    /// Bilinear sample of ground level 0 at fixed-point texel coordinates (texel centres at
    /// half-integers).
    #[inline(always)]
    fn ground_bilinear(&self, north_fx: u32, east_fx: u32) -> u8 {
        let half = 1u32 << (FIXED_BITS - 1);
        let (north, east) = (north_fx.wrapping_sub(half), east_fx.wrapping_sub(half));
        let (row, column) = (north >> FIXED_BITS, east >> FIXED_BITS);
        // 8 fraction bits are plenty for 8-bit output.
        let fr = (north >> (FIXED_BITS - 8)) & 0xFF;
        let fc = (east >> (FIXED_BITS - 8)) & 0xFF;
        // Level 0 sits at the atlas' start; its mask is the side minus one.
        let mask = self.ground.levels[0].1;
        let stride_log2 = self.ground.size_log2;
        let rows = [row & mask, (row + 1) & mask].map(|r| (r as usize) << stride_log2);
        let columns = [column & mask, (column + 1) & mask].map(|c| c as usize);
        let texels = &self.ground.texels;
        let t = |r: usize, c: usize| u32::from(texels[rows[r] + columns[c]]);
        let top = t(0, 0) * (256 - fc) + t(0, 1) * fc;
        let bottom = t(1, 0) * (256 - fc) + t(1, 1) * fc;
        ((top * (256 - fr) + bottom * fr + (1 << 15)) >> 16) as u8
    }
}

#[cfg(test)]
mod tests;
