//! The rays that may meet the UGV, [`LANES`] at a time: first the arithmetic of every lane's
//! ray (the box's slabs, the plate's coordinates, then, unless every lane meets the box, the
//! ground point and the shadow's test) in loops over arrays without branches, which the
//! compiler turns into SIMD (AVX2 where the CPU has it), then each pixel's
//! gray from those with its texture loads. Each value comes from the same operations in the
//! same order as it would for one ray on its own, so the order of the rays changes no pixel.

use super::{
    ground_footprint, Camera, FrameSetup, GroundFootprint, GroundPoint, PLATE_GRAY, SKY_GRAY,
    TYRE_HEIGHT_M, V3,
};

/// Rays per batch.
pub(super) const LANES: usize = 8;

type Lanes = [f32; LANES];

/// A batch of rays: NED (`d`, through pixel centres, camera axis component 1) and the same in
/// the UGV's frame (`e`), component by component.
#[derive(Default)]
pub(super) struct Rays {
    d: [Lanes; 3],
    e: [Lanes; 3],
}

impl Rays {
    /// Lane `i`: NED ray `d`, `e` in the UGV's frame.
    #[inline(always)]
    pub fn set(&mut self, i: usize, d: &V3, e: &V3) {
        for axis in 0..3 {
            self.d[axis][i] = d[axis];
            self.e[axis][i] = e[axis];
        }
    }
}

/// What each ray of a batch meets, for [`Camera::gray`].
#[derive(Default)]
struct Hits {
    /// The ray enters the UGV's box, at `near` (units of the ray; <= 0 from inside), through
    /// a face across `axis` (0 front / rear, 1 sides, 2 top / bottom) on its `positive` side.
    in_box: [bool; LANES],
    near: Lanes,
    axis: [u8; LANES],
    positive: [bool; LANES],
    /// Where it meets the top plate, in marker sides from the marker's corner: across, down.
    across: Lanes,
    down: Lanes,
    /// Height of the entry point above the ground, m (on a side).
    height_m: Lanes,
    /// It meets the ground (below the horizon), with this footprint, in the UGV's shadow.
    on_ground: [bool; LANES],
    ground: [GroundFootprint; LANES],
    shadowed: [bool; LANES],
}

/// The reciprocals of a ray's components, for [`slabs`].
#[inline(always)]
fn reciprocal(e: &V3) -> V3 {
    e.map(|c| 1.0 / c)
}

/// Where the ray from `o` (UGV frame) whose components' reciprocals are `inv_e` enters the
/// UGV's box: the entry distance, whether it enters at all and the entry's axis (see
/// [`Hits`]).
#[inline(always)]
fn slabs(s: &FrameSetup, o: &V3, inv_e: &V3) -> (f32, bool, u8) {
    let slab = |axis: usize, lo: f32, hi: f32| {
        let inv = inv_e[axis];
        let (t1, t2) = ((lo - o[axis]) * inv, (hi - o[axis]) * inv);
        (t1.min(t2), t1.max(t2))
    };
    let (x_near, x_far) = slab(0, -s.half_length_m, s.half_length_m);
    let (y_near, y_far) = slab(1, -s.half_width_m, s.half_width_m);
    let (z_near, z_far) = slab(2, -s.plate_height_m, 0.0);
    let near = x_near.max(y_near).max(z_near);
    let far = x_far.min(y_far).min(z_far);
    let axis = if near == z_near {
        2
    } else if near == x_near {
        0
    } else {
        1
    };
    (near, near <= far && far > 0.0, axis)
}

/// The arithmetic of [`Hits`] for every lane of `rays`: the box, then, unless every lane meets
/// it, the ground and the shadow.
#[inline(always)]
fn hits(s: &FrameSetup, rays: &Rays) -> Hits {
    let o = &s.ugv_origin;
    let mut h = Hits::default();
    for i in 0..LANES {
        let e = [rays.e[0][i], rays.e[1][i], rays.e[2][i]];
        // The box.
        let (near, in_box, axis) = slabs(s, o, &reciprocal(&e));
        h.in_box[i] = in_box;
        h.near[i] = near;
        h.axis[i] = axis;
        let along_axis = if axis == 0 {
            e[0]
        } else if axis == 1 {
            e[1]
        } else {
            e[2]
        };
        h.positive[i] = along_axis > 0.0;
        let forward = o[0] + near * e[0];
        let right = o[1] + near * e[1];
        h.across[i] = (right - s.marker_right_m) * s.inv_marker_side + 0.5;
        h.down[i] = (s.marker_forward_m - forward) * s.inv_marker_side + 0.5;
        h.height_m[i] = -(o[2] + near * e[2]);
    }
    if h.in_box.iter().all(|&b| b) {
        // Every lane meets the UGV (as over the plate, low): no gray reads the ground.
        return h;
    }
    for i in 0..LANES {
        let e = [rays.e[0][i], rays.e[1][i], rays.e[2][i]];
        let d = [rays.d[0][i], rays.d[1][i], rays.d[2][i]];
        // The ground.
        h.on_ground[i] = d[2] > 1e-6 && s.ground_visible;
        h.ground[i] = ground_footprint(s, &d);
        // The shadow: the ground point's ray toward the sun meets the box.
        let t = -o[2] / e[2];
        let ground = [o[0] + t * e[0], o[1] + t * e[1], 0.0];
        h.shadowed[i] = slabs(s, &ground, &s.inv_toward_sun_ugv).1;
    }
    h
}

impl Camera {
    /// The grays along `rays` into `out` (at most [`LANES`]): the UGV, or the ground (in its
    /// shadow or not), or the sky.
    pub(super) fn grays(&self, s: &FrameSetup, rays: &Rays, out: &mut [u8]) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU has AVX2, checked just above.
            return unsafe { self.grays_avx2(s, rays, out) };
        }
        self.grays_portable(s, rays, out);
    }

    /// [`Camera::grays`] compiled for AVX2: a batch's arithmetic in one register per value
    /// instead of two. The same operations (no fused multiply-adds), so the same grays.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2")]
    unsafe fn grays_avx2(&self, s: &FrameSetup, rays: &Rays, out: &mut [u8]) {
        self.grays_portable(s, rays, out);
    }

    #[inline(always)]
    fn grays_portable(&self, s: &FrameSetup, rays: &Rays, out: &mut [u8]) {
        let h = hits(s, rays);
        // The marker's grays of every lane when one meets the plate from above.
        let plate = (0..LANES).any(|i| h.in_box[i] && h.axis[i] == 2);
        let marker = if plate {
            self.marker.sample(s.marker_level, &h.across, &h.down)
        } else {
            [0.0; LANES]
        };
        for (i, p) in out.iter_mut().enumerate() {
            *p = self.gray(s, &h, i, rays.d[2][i], marker[i]);
        }
    }

    /// The gray of lane `i` of `h`, whose NED ray's down component is `down` and whose point
    /// of the plate, if on the marker, has the marker's gray `marker`.
    #[inline(always)]
    fn gray(&self, s: &FrameSetup, h: &Hits, i: usize, down: f32, marker: f32) -> u8 {
        if h.in_box[i] {
            if h.near[i] <= 0.0 {
                // The camera is inside the box.
                return s.tyre[0];
            }
            let axis = usize::from(h.axis[i]);
            if axis == 2 {
                // The top plate, from above.
                let (across, down) = (h.across[i], h.down[i]);
                if (0.0..1.0).contains(&across) && (0.0..1.0).contains(&down) {
                    return (marker + 0.5) as u8;
                }
                return PLATE_GRAY;
            }
            let face = 2 * axis + usize::from(h.positive[i]);
            return if h.height_m[i] < TYRE_HEIGHT_M as f32 {
                s.tyre[face]
            } else {
                s.body[face]
            };
        }
        if !h.on_ground[i] {
            return SKY_GRAY;
        }
        let texel = self.ground_texel(s, &GroundPoint::new(s, &h.ground[i], down));
        if h.shadowed[i] {
            ((u32::from(texel) * s.shadow_256 + 128) >> 8) as u8
        } else {
            texel
        }
    }
}

#[cfg(test)]
mod tests {
    use nalgebra::{UnitQuaternion, Vector3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::super::{along, CameraParams, Light, Scene};
    use super::*;
    use crate::world::{UgvParams, UgvState};

    /// On a CPU with AVX2 (this one), `grays` runs the AVX2 build: it must give what the
    /// portable build gives for every pixel, from above the plate to where the UGV is small.
    #[test]
    fn the_avx2_batch_gives_the_portable_grays() {
        let camera = Camera::new(CameraParams::default(), lvs::marker::generate(256), 0.6, 1)
            .expect("valid camera");
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let ugv_params = UgvParams::default();
        for height_m in [0.3, 0.8, 2.0, 3.5, 8.0] {
            let ugv = UgvState::parked(0.0, 0.0, rng.random_range(-3.0..3.0));
            let offset = Vector3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                -height_m,
            );
            let scene = Scene {
                camera_position_ned_m: ugv.marker_ned_m(&ugv_params) + offset,
                attitude: UnitQuaternion::from_euler_angles(
                    rng.random_range(-0.4..0.4),
                    rng.random_range(-0.4..0.4),
                    rng.random_range(-3.0..3.0),
                ),
                body_rates_frd_rad_s: Vector3::zeros(),
                ugv,
                ugv_params,
                light: Light::default(),
            };
            let s = camera.setup(&scene);
            let (w, h) = (640, 480);
            let (mut fast, mut portable) = ([0u8; LANES], [0u8; LANES]);
            let mut plate = 0;
            for v in 0..h {
                let (ray_row, ugv_row) = (
                    along(&s.ray0, &s.ray_dv, v as f32),
                    along(&s.ugv_ray0, &s.ugv_dv, v as f32),
                );
                for u in (0..w).step_by(LANES) {
                    let mut rays = Rays::default();
                    for i in 0..LANES {
                        let uf = (u + i) as f32;
                        rays.set(
                            i,
                            &along(&ray_row, &s.ray_du, uf),
                            &along(&ugv_row, &s.ugv_du, uf),
                        );
                    }
                    camera.grays(&s, &rays, &mut fast);
                    camera.grays_portable(&s, &rays, &mut portable);
                    assert_eq!(fast, portable, "height {height_m} m, row {v}, column {u}");
                    plate += hits(&s, &rays).in_box.iter().filter(|&&b| b).count();
                }
            }
            assert!(plate > 0, "height {height_m} m: the UGV is in view");
        }
    }
}
