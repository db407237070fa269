//! Named observation layouts: which values the policy sees, in which order. A policy file
//! declares the layout it was trained on, and the companion refuses a layout it cannot build.
//! [`Observer`] builds them, in training and in flight alike.

use crate::state::STATE_LEN;
use crate::track::{MarkerTrack, Pinhole, TrackParams, VehicleState};
use crate::LvsOutput;

/// The range value of a rangefinder out of range, m (PX4's DISTANCE_SENSOR max_distance in
/// `sitl`).
pub const RANGE_OUT_OF_RANGE_M: f32 = 15.0;

/// The `marker_unseen_s` value of a marker unseen this long or never seen, s.
pub const UNSEEN_CAP_S: f32 = 5.0;

/// An observation layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObservationLayout {
    /// The paper's state: the 9 ghosted 3x3 LVS values.
    Lvs9,
    /// The 9 LVS values, then the rangefinder's distance to what is below (m) and the UAV's
    /// velocity estimate in NED (m/s): 13 values.
    Lvs9AltVel,
    /// `lvs9_alt_vel`, then the marker's track ([`crate::track`]): its offset from the UAV
    /// (NED m), the UGV's velocity (NED m/s), both 0 before the first sighting, and the time
    /// since the marker was last found (s, at most [`UNSEEN_CAP_S`]): 18 values.
    Lvs9Track,
    /// `lvs9_alt_vel` of this frame, then of the frame before and of the one before that
    /// (fields suffixed `_prev1`, `_prev2`): 39 values, a short memory from which the policy can
    /// read how the marker moves across the 3x3 state. Until a flight has had three frames,
    /// the missing ones repeat its first.
    Lvs9AltVelHistory,
}

/// The values of `lvs9_alt_vel`.
const ALT_VEL_LEN: usize = STATE_LEN + 4;

/// Frames before this one that `lvs9_alt_vel_h3` carries.
const HISTORY_FRAMES: usize = 2;

impl ObservationLayout {
    pub const ALL: [ObservationLayout; 4] = [
        Self::Lvs9,
        Self::Lvs9AltVel,
        Self::Lvs9Track,
        Self::Lvs9AltVelHistory,
    ];

    /// The name a policy file carries.
    pub fn name(self) -> &'static str {
        match self {
            Self::Lvs9 => "lvs9",
            Self::Lvs9AltVel => "lvs9_alt_vel",
            Self::Lvs9Track => "lvs9_track",
            Self::Lvs9AltVelHistory => "lvs9_alt_vel_h3",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|l| l.name() == name)
    }

    /// Number of values.
    pub fn n_values(self) -> usize {
        self.fields().len()
    }

    /// Names of the values, in order (with units where they have one).
    pub fn fields(self) -> &'static [&'static str] {
        const ALT_VEL: [&str; ALT_VEL_LEN] = alt_vel_fields!("");
        const TRACK: [&str; 5] = [
            "marker_north_m",
            "marker_east_m",
            "ugv_velocity_north_m_s",
            "ugv_velocity_east_m_s",
            "marker_unseen_s",
        ];
        // Every layout but the history is a prefix of the track's.
        const LVS9_TRACK: [&str; ALT_VEL_LEN + 5] = join(ALT_VEL, TRACK);
        const HISTORY: [&str; ALT_VEL_LEN * (1 + HISTORY_FRAMES)] = join(
            join::<ALT_VEL_LEN, ALT_VEL_LEN, { 2 * ALT_VEL_LEN }>(
                ALT_VEL,
                alt_vel_fields!("_prev1"),
            ),
            alt_vel_fields!("_prev2"),
        );
        match self {
            Self::Lvs9 => &LVS9_TRACK[..STATE_LEN],
            Self::Lvs9AltVel => &LVS9_TRACK[..ALT_VEL_LEN],
            Self::Lvs9Track => &LVS9_TRACK,
            Self::Lvs9AltVelHistory => &HISTORY,
        }
    }
}

/// The names of `lvs9_alt_vel`'s values, each with `suffix`.
macro_rules! alt_vel_fields {
    ($suffix:literal) => {
        [
            concat!("lvs_0", $suffix),
            concat!("lvs_1", $suffix),
            concat!("lvs_2", $suffix),
            concat!("lvs_3", $suffix),
            concat!("lvs_4", $suffix),
            concat!("lvs_5", $suffix),
            concat!("lvs_6", $suffix),
            concat!("lvs_7", $suffix),
            concat!("lvs_8", $suffix),
            concat!("range_m", $suffix),
            concat!("velocity_north_m_s", $suffix),
            concat!("velocity_east_m_s", $suffix),
            concat!("velocity_down_m_s", $suffix),
        ]
    };
}
use alt_vel_fields;

/// `a` then `b` (N = A + B).
const fn join<const A: usize, const B: usize, const N: usize>(
    a: [&'static str; A],
    b: [&'static str; B],
) -> [&'static str; N] {
    assert!(A + B == N);
    let mut out = [""; N];
    let mut i = 0;
    while i < N {
        out[i] = if i < A { a[i] } else { b[i - A] };
        i += 1;
    }
    out
}

impl ObservationLayout {
    /// The range of each value, in order: the 3x3 state in [0, 1], the rangefinder in
    /// [0, RANGE_OUT_OF_RANGE_M], the time unseen in [0, UNSEEN_CAP_S]; velocities and offsets
    /// are estimates without a bound (+-infinity).
    pub fn bounds(self) -> Vec<[f32; 2]> {
        self.fields()
            .iter()
            .map(|field| match field.split("_prev").next().unwrap_or(field) {
                f if f.starts_with("lvs_") => [0.0, 1.0],
                "range_m" => [0.0, RANGE_OUT_OF_RANGE_M],
                "marker_unseen_s" => [0.0, UNSEEN_CAP_S],
                _ => [f32::NEG_INFINITY, f32::INFINITY],
            })
            .collect()
    }
}

/// Builds a layout's observations frame by frame: keeps the marker's track and the frames
/// a history layout carries.
#[derive(Clone, Debug)]
pub struct Observer {
    layout: ObservationLayout,
    track: MarkerTrack,
    dt_s: f64,
    /// The `lvs9_alt_vel` values of the frames before this one, the latest first (at most
    /// `HISTORY_FRAMES`).
    history: Vec<[f32; ALT_VEL_LEN]>,
}

impl Observer {
    /// An observer for frames of `camera`, one every `dt_s` (the control period).
    pub fn new(layout: ObservationLayout, camera: Pinhole, dt_s: f64) -> Self {
        Self {
            layout,
            track: MarkerTrack::new(TrackParams::default(), camera, dt_s),
            dt_s,
            history: Vec::with_capacity(HISTORY_FRAMES + 1),
        }
    }

    /// Forgets the flight (the track, the history).
    pub fn reset(&mut self) {
        self.track.reset();
        self.history.clear();
    }

    /// The observation of this frame from the LVS's output and the vehicle's own sensors.
    pub fn observe(&mut self, lvs: &LvsOutput, vehicle: &VehicleState, out: &mut Vec<f32>) {
        self.track.update(lvs, vehicle);
        out.clear();
        out.extend_from_slice(&lvs.state);
        if self.layout == ObservationLayout::Lvs9 {
            return;
        }
        let v = vehicle.velocity_ned_m_s.map(|x| x as f32);
        out.push(vehicle.range_m.map_or(RANGE_OUT_OF_RANGE_M, |r| r as f32));
        out.extend_from_slice(v.as_slice());
        match self.layout {
            ObservationLayout::Lvs9AltVel => return,
            ObservationLayout::Lvs9AltVelHistory => return self.append_history(out),
            _ => {}
        }
        let (offset, ugv) = self.track.estimate().map_or(([0.0; 2], [0.0; 2]), |t| {
            (
                [t.offset_ne_m.x as f32, t.offset_ne_m.y as f32],
                [
                    t.target_velocity_ne_m_s.x as f32,
                    t.target_velocity_ne_m_s.y as f32,
                ],
            )
        });
        out.extend_from_slice(&offset);
        out.extend_from_slice(&ugv);
        let unseen_s = if self.track.estimate().is_none() {
            UNSEEN_CAP_S
        } else {
            (lvs.frames_since_detection as f32 * self.dt_s as f32).min(UNSEEN_CAP_S)
        };
        out.push(unseen_s);
    }

    /// Appends the frames before this one to `out`, which holds this frame's `lvs9_alt_vel`,
    /// and remembers this frame.
    fn append_history(&mut self, out: &mut Vec<f32>) {
        let mut now = [0.0; ALT_VEL_LEN];
        now.copy_from_slice(out);
        for k in 0..HISTORY_FRAMES {
            let frame = self.history.get(k).or(self.history.last()).unwrap_or(&now);
            out.extend_from_slice(frame);
        }
        self.history.insert(0, now);
        self.history.truncate(HISTORY_FRAMES);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::track::tests::camera;
    use nalgebra::{UnitQuaternion, Vector3};

    #[test]
    fn names_round_trip_and_lengths_match_what_observe_builds() {
        let lvs = LvsOutput {
            state: [0.5; STATE_LEN],
            ..LvsOutput::lost_for(3)
        };
        let vehicle = VehicleState {
            attitude: UnitQuaternion::identity(),
            velocity_ned_m_s: Vector3::new(1.0, 0.0, -0.5),
            range_m: None,
        };
        for layout in ObservationLayout::ALL {
            assert_eq!(ObservationLayout::from_name(layout.name()), Some(layout));
            let mut obs = Vec::new();
            Observer::new(layout, camera(), 0.1).observe(&lvs, &vehicle, &mut obs);
            assert_eq!(obs.len(), layout.n_values());
            assert_eq!(obs[..STATE_LEN], [0.5; STATE_LEN]);
            if layout != ObservationLayout::Lvs9 {
                assert_eq!(obs[9..13], [RANGE_OUT_OF_RANGE_M, 1.0, 0.0, -0.5]);
            }
            let bounds = layout.bounds();
            assert_eq!(bounds.len(), layout.n_values());
            assert!(obs
                .iter()
                .zip(&bounds)
                .all(|(v, [low, high])| low <= v && v <= high));
        }
        let track = ObservationLayout::Lvs9Track.bounds();
        assert_eq!(track[9], [0.0, RANGE_OUT_OF_RANGE_M]);
        assert_eq!(track[17], [0.0, UNSEEN_CAP_S]);
        assert_eq!(track[10], [f32::NEG_INFINITY, f32::INFINITY]);
        assert_eq!(ObservationLayout::Lvs9.n_values(), 9);
        assert_eq!(ObservationLayout::Lvs9Track.n_values(), 18);
        assert_eq!(ObservationLayout::from_name("lvs10"), None);
    }

    #[test]
    fn the_history_layout_carries_the_two_frames_before_and_repeats_the_first_until_then() {
        let mut observer = Observer::new(ObservationLayout::Lvs9AltVelHistory, camera(), 0.1);
        let lvs = LvsOutput::lost_for(0);
        let mut obs = Vec::new();
        let mut observe = |north_m_s: f64, observer: &mut Observer| {
            let vehicle = VehicleState {
                attitude: UnitQuaternion::identity(),
                velocity_ned_m_s: Vector3::new(north_m_s, 0.0, 0.0),
                range_m: Some(3.0),
            };
            observer.observe(&lvs, &vehicle, &mut obs);
            assert_eq!(obs.len(), 39);
            // The north velocity of this frame, of the one before, of the one before that.
            [obs[10], obs[10 + 13], obs[10 + 26]]
        };
        assert_eq!(observe(1.0, &mut observer), [1.0, 1.0, 1.0]);
        assert_eq!(observe(2.0, &mut observer), [2.0, 1.0, 1.0]);
        assert_eq!(observe(3.0, &mut observer), [3.0, 2.0, 1.0]);
        assert_eq!(observe(4.0, &mut observer), [4.0, 3.0, 2.0]);
        observer.reset();
        assert_eq!(observe(5.0, &mut observer), [5.0, 5.0, 5.0], "a new flight");
        let fields = ObservationLayout::Lvs9AltVelHistory.fields();
        assert_eq!(fields[10 + 26], "velocity_north_m_s_prev2");
        let bounds = ObservationLayout::Lvs9AltVelHistory.bounds();
        assert_eq!(bounds[9 + 13], [0.0, RANGE_OUT_OF_RANGE_M]);
        assert_eq!(bounds[8 + 26], [0.0, 1.0]);
    }

    #[test]
    fn the_track_layout_shows_the_offset_the_ugv_velocity_and_the_time_unseen() {
        let mut observer = Observer::new(ObservationLayout::Lvs9Track, camera(), 0.1);
        let vehicle = VehicleState {
            attitude: UnitQuaternion::identity(),
            velocity_ned_m_s: Vector3::zeros(),
            range_m: Some(2.0),
        };
        let mut obs = Vec::new();
        observer.observe(&LvsOutput::lost_for(0), &vehicle, &mut obs);
        assert_eq!(obs[13..], [0.0, 0.0, 0.0, 0.0, UNSEEN_CAP_S], "never seen");
        // The marker 1 m east (the right edge of a 120 deg camera is 60 deg off, 2 m down).
        let right_px = 159.5 + camera().focal_length_px() as f32 / 2.0;
        observer.observe(&LvsOutput::found_at([right_px, 119.5]), &vehicle, &mut obs);
        assert!(
            (obs[14] - 1.0).abs() < 1e-5 && obs[13].abs() < 1e-6,
            "{obs:?}"
        );
        assert_eq!(
            obs[15..],
            [0.0, 0.0, 0.0],
            "first sighting: UGV still, seen now"
        );
        let lvs = LvsOutput::lost_for(4);
        observer.observe(&lvs, &vehicle, &mut obs);
        assert!((obs[17] - 0.4).abs() < 1e-6, "{obs:?}");
        observer.reset();
        observer.observe(&lvs, &vehicle, &mut obs);
        assert_eq!(obs[17], UNSEEN_CAP_S);
    }
}
