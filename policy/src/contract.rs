//! The contract a policy file carries in its ONNX `metadata_props`.

use std::collections::BTreeMap;
use std::fmt::Display;
use std::str::FromStr;

use lvs::layout::ObservationLayout;
use lvs::track::{MarkerTrack, Pinhole, TrackParams, VehicleState};
use lvs::LvsOutput;

use crate::{PolicyError, ACTION_FRAME};

/// `metadata_props` keys of the contract.
pub mod keys {
    pub const LAYOUT: &str = "landing.layout";
    pub const ACTION_SCALE_M_S: &str = "landing.action_scale_m_s";
    pub const ACTION_FINE_SCALE_M_S: &str = "landing.action_fine_scale_m_s";
    pub const ACTION_BASE: &str = "landing.action_base";
    pub const ACTION_FRAME: &str = "landing.action_frame";
    pub const CONTROL_RATE_HZ: &str = "landing.control_rate_hz";
    pub const CAMERA_WIDTH_PX: &str = "landing.camera_width_px";
    pub const CAMERA_HEIGHT_PX: &str = "landing.camera_height_px";
    pub const CAMERA_FOV_DEG: &str = "landing.camera_fov_deg";
    pub const CAMERA_MODEL: &str = "landing.camera_model";
    pub const MARKER_SIDE_M: &str = "landing.marker_side_m";
    /// Prefix of every provenance entry (`provenance.algo`, `provenance.seed`, ...).
    pub const PROVENANCE_PREFIX: &str = "provenance.";
}

/// The lenses a policy can have been trained through: the ideal pinhole, or a calibrated lens
/// (`lvs::lens::Distortion::name`) whose frames were rectified to it.
pub const CAMERA_MODELS: [&str; 3] = ["pinhole", "plumb_bob", "equidistant"];

/// What a policy file promises and assumes.
#[derive(Debug, Clone, PartialEq)]
pub struct Contract {
    /// The observation the network reads, in order (`landing.layout`).
    pub layout: ObservationLayout,
    /// Velocity per unit action, m/s, for (north, east, down) (`landing.action_scale_m_s`, e.g.
    /// "2,2,1"): the velocity of a full command (+-1), the PX4 velocity limits the actor was
    /// trained under.
    pub action_scale_m_s: [f32; 3],
    /// Velocity per unit action near zero, m/s, for (north, east, down)
    /// (`landing.action_fine_scale_m_s`; a file without the key: `action_scale_m_s`, the
    /// linear map). Each in (0, `action_scale_m_s`]; below it, the map is the cubic of
    /// [`ActionMap::velocity_ned_m_s`]: fine commands near hover, the full scale at +-1.
    pub action_fine_scale_m_s: [f32; 3],
    /// What the action's north and east velocities are added to (`landing.action_base`, one
    /// of [`ActionBase::name`]s; a file without the key: `zero`).
    pub action_base: ActionBase,
    /// Actions per second the policy was trained at (`landing.control_rate_hz`).
    pub control_rate_hz: f64,
    /// Camera image width the LVS state was computed from, pixels (`landing.camera_width_px`).
    pub camera_width_px: u32,
    /// Camera image height, pixels (`landing.camera_height_px`).
    pub camera_height_px: u32,
    /// Camera horizontal field of view, degrees (`landing.camera_fov_deg`).
    pub camera_fov_deg: f64,
    /// The lens of the frames it was trained on (`landing.camera_model`, one of
    /// [`CAMERA_MODELS`]; a file without the key: `pinhole`). Whatever the lens, the LVS saw
    /// its frames rectified to the pinhole above.
    pub camera_model: String,
    /// Side of the printed marker, metres (`landing.marker_side_m`).
    pub marker_side_m: f64,
    /// How the policy was made: algo, seed, episodes, preset, command, git commit...
    /// (`provenance.<key>`).
    pub provenance: BTreeMap<String, String>,
}

impl Contract {
    /// The contract as ONNX `metadata_props` entries (key, value), in a fixed order.
    pub fn to_metadata(&self) -> Vec<(String, String)> {
        let s = self.action_scale_m_s;
        let f = self.action_fine_scale_m_s;
        let mut out = vec![
            (keys::LAYOUT, self.layout.name().to_string()),
            (
                keys::ACTION_SCALE_M_S,
                format!("{},{},{}", s[0], s[1], s[2]),
            ),
            (keys::ACTION_FRAME, ACTION_FRAME.to_string()),
            (keys::CONTROL_RATE_HZ, self.control_rate_hz.to_string()),
            (keys::CAMERA_WIDTH_PX, self.camera_width_px.to_string()),
            (keys::CAMERA_HEIGHT_PX, self.camera_height_px.to_string()),
            (keys::CAMERA_FOV_DEG, self.camera_fov_deg.to_string()),
            (keys::CAMERA_MODEL, self.camera_model.clone()),
            (keys::MARKER_SIDE_M, self.marker_side_m.to_string()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect::<Vec<_>>();
        if self.action_base != ActionBase::Zero {
            out.insert(
                2,
                (
                    keys::ACTION_BASE.to_string(),
                    self.action_base.name().to_string(),
                ),
            );
        }
        if f != s {
            out.insert(
                2,
                (
                    keys::ACTION_FINE_SCALE_M_S.to_string(),
                    format!("{},{},{}", f[0], f[1], f[2]),
                ),
            );
        }
        out.extend(
            self.provenance
                .iter()
                .map(|(k, v)| (format!("{}{k}", keys::PROVENANCE_PREFIX), v.clone())),
        );
        out
    }

    /// Reads a contract from `metadata_props` entries. Unknown keys are ignored; a missing or
    /// unparseable contract key is a [`PolicyError::Metadata`] naming it.
    pub fn from_metadata(entries: &[(String, String)]) -> Result<Contract, PolicyError> {
        let get = |key: &str| -> Result<&str, PolicyError> {
            entries
                .iter()
                .find(|(k, _)| k == key)
                .map(|(_, v)| v.trim())
                .ok_or_else(|| PolicyError::metadata(key, "missing"))
        };
        let layout_name = get(keys::LAYOUT)?;
        let layout = ObservationLayout::from_name(layout_name).ok_or_else(|| {
            let known: Vec<_> = ObservationLayout::ALL.iter().map(|l| l.name()).collect();
            PolicyError::metadata(
                keys::LAYOUT,
                format!(
                    "unknown layout {layout_name:?} (known: {})",
                    known.join(", ")
                ),
            )
        })?;
        let frame = get(keys::ACTION_FRAME)?;
        if frame != ACTION_FRAME {
            return Err(PolicyError::metadata(
                keys::ACTION_FRAME,
                format!("unsupported frame {frame:?} (only {ACTION_FRAME:?})"),
            ));
        }
        let action_scale_m_s = speeds(keys::ACTION_SCALE_M_S, get(keys::ACTION_SCALE_M_S)?)?;
        let action_fine_scale_m_s = match get(keys::ACTION_FINE_SCALE_M_S) {
            Err(_) => action_scale_m_s,
            Ok(text) => {
                let fine = speeds(keys::ACTION_FINE_SCALE_M_S, text)?;
                if fine.iter().zip(&action_scale_m_s).any(|(f, s)| f > s) {
                    return Err(PolicyError::metadata(
                        keys::ACTION_FINE_SCALE_M_S,
                        format!("{text:?}: no fine scale may exceed its action scale"),
                    ));
                }
                fine
            }
        };
        let action_base = match get(keys::ACTION_BASE) {
            Err(_) => ActionBase::Zero,
            Ok(text) => ActionBase::from_name(text).ok_or_else(|| {
                let known: Vec<_> = ActionBase::ALL.iter().map(|b| b.name()).collect();
                PolicyError::metadata(
                    keys::ACTION_BASE,
                    format!("unknown base {text:?} (known: {})", known.join(", ")),
                )
            })?,
        };
        let positive = |key: &str| -> Result<f64, PolicyError> {
            let v: f64 = parse(key, get(key)?)?;
            if v.is_finite() && v > 0.0 {
                Ok(v)
            } else {
                Err(PolicyError::metadata(
                    key,
                    format!("{v} must be finite and > 0"),
                ))
            }
        };
        let pixels = |key: &str| -> Result<u32, PolicyError> {
            match parse::<u32>(key, get(key)?)? {
                0 => Err(PolicyError::metadata(key, "must be > 0")),
                v => Ok(v),
            }
        };
        let camera_fov_deg = positive(keys::CAMERA_FOV_DEG)?;
        if camera_fov_deg >= 180.0 {
            return Err(PolicyError::metadata(
                keys::CAMERA_FOV_DEG,
                format!("{camera_fov_deg} must be < 180"),
            ));
        }
        let camera_model = get(keys::CAMERA_MODEL).unwrap_or("pinhole").to_string();
        if !CAMERA_MODELS.contains(&camera_model.as_str()) {
            return Err(PolicyError::metadata(
                keys::CAMERA_MODEL,
                format!(
                    "unknown camera model {camera_model:?} (known: {})",
                    CAMERA_MODELS.join(", ")
                ),
            ));
        }
        let provenance = entries
            .iter()
            .filter_map(|(k, v)| {
                k.strip_prefix(keys::PROVENANCE_PREFIX)
                    .map(|k| (k.to_string(), v.clone()))
            })
            .collect();
        Ok(Contract {
            layout,
            action_scale_m_s,
            action_fine_scale_m_s,
            action_base,
            control_rate_hz: positive(keys::CONTROL_RATE_HZ)?,
            camera_width_px: pixels(keys::CAMERA_WIDTH_PX)?,
            camera_height_px: pixels(keys::CAMERA_HEIGHT_PX)?,
            camera_fov_deg,
            camera_model,
            marker_side_m: positive(keys::MARKER_SIDE_M)?,
            provenance,
        })
    }

    /// The camera the LVS state was computed through: the pinhole of `camera_width_px`,
    /// `camera_height_px` and `camera_fov_deg`.
    pub fn pinhole(&self) -> Pinhole {
        Pinhole {
            width_px: self.camera_width_px,
            height_px: self.camera_height_px,
            fov_deg: self.camera_fov_deg,
        }
    }

    /// How this policy's actions become velocities.
    pub fn action_map(&self) -> ActionMap {
        ActionMap {
            scale_m_s: self.action_scale_m_s,
            fine_scale_m_s: self.action_fine_scale_m_s,
            base: self.action_base,
        }
    }

    /// The velocity command for an action on top of the base velocity `base_ne_m_s`
    /// ([`ActionMap::velocity_ned_m_s`] of [`Contract::action_map`]). A NaN component stays
    /// NaN: check [`Policy::act`]'s result.
    pub fn velocity_ned_m_s(&self, action: [f32; 3], base_ne_m_s: [f32; 2]) -> [f32; 3] {
        self.action_map().velocity_ned_m_s(action, base_ne_m_s)
    }
}

/// What a policy's north and east velocities are added to (`landing.action_base`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActionBase {
    /// Nothing: the action is the velocity (`zero`).
    Zero,
    /// The UGV's velocity as the marker's track estimates it from the LVS's detections and
    /// PX4's attitude, velocity and range ([`lvs::track::MarkerTrack`], bounded by the
    /// horizontal action scale; zero until the marker is first seen) (`ugv_track`). Holding
    /// station over the UGV is then the zero action at any UGV speed.
    UgvTrack,
}

impl ActionBase {
    pub const ALL: [ActionBase; 2] = [ActionBase::Zero, ActionBase::UgvTrack];

    /// The name a policy file carries.
    pub fn name(self) -> &'static str {
        match self {
            ActionBase::Zero => "zero",
            ActionBase::UgvTrack => "ugv_track",
        }
    }

    pub fn from_name(name: &str) -> Option<ActionBase> {
        Self::ALL.into_iter().find(|b| b.name() == name)
    }
}

/// How an action in [-1, 1]^3 becomes a local-NED velocity, per axis (north, east, down): the
/// contract's `action_scale_m_s` (a full command), `action_fine_scale_m_s` (per unit near
/// zero; equal to the scale, the map is linear) and `action_base` (what the horizontal
/// command is added to, [`Feedforward`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ActionMap {
    pub scale_m_s: [f32; 3],
    pub fine_scale_m_s: [f32; 3],
    pub base: ActionBase,
}

impl ActionMap {
    /// The linear map: `scale_m_s` per unit action, from zero.
    pub fn linear(scale_m_s: [f32; 3]) -> Self {
        Self {
            scale_m_s,
            fine_scale_m_s: scale_m_s,
            base: ActionBase::Zero,
        }
    }

    /// Each axis's `f a + (s - f) a^3` m/s (the linear `s a` when `f = s`), `a` clamped to
    /// [-1, 1].
    fn scaled_m_s(&self, action: [f32; 3]) -> [f32; 3] {
        std::array::from_fn(|i| {
            let (s, f) = (self.scale_m_s[i], self.fine_scale_m_s[i]);
            let a = action[i].clamp(-1.0, 1.0);
            if f == s {
                a * s
            } else {
                f * a + (s - f) * a * a * a
            }
        })
    }

    /// The velocity command for an action on top of the base velocity `base_ne_m_s` (north,
    /// east; [`Feedforward::velocity_ne_m_s`], zero for [`ActionBase::Zero`]): each component
    /// clamped to [-1, 1] (the tanh range) and mapped to `f a + (s - f) a^3` m/s, with `s` of
    /// `scale_m_s` and `f` of `fine_scale_m_s` (with `f = s`, the linear `s a`), the north and
    /// east ones added to the base and clamped to +-`s`. The action's components are (north,
    /// east, down) in local NED, so the result is a local-NED velocity in m/s (down
    /// positive), ready for SET_POSITION_TARGET_LOCAL_NED. A NaN component stays NaN.
    pub fn velocity_ned_m_s(&self, action: [f32; 3], base_ne_m_s: [f32; 2]) -> [f32; 3] {
        let mut v = self.scaled_m_s(action);
        for i in 0..2 {
            let s = self.scale_m_s[i];
            v[i] = (base_ne_m_s[i] + v[i]).clamp(-s, s);
        }
        v
    }

    /// The action whose [`ActionMap::velocity_ned_m_s`] on `base_ne_m_s` is
    /// `velocity_ned_m_s`, each component clamped to [-1, 1]: how a controller that computes
    /// velocities (the PID baseline) speaks a policy's contract.
    pub fn action_for_velocity_ned_m_s(
        &self,
        velocity_ned_m_s: [f64; 3],
        base_ne_m_s: [f64; 2],
    ) -> [f32; 3] {
        std::array::from_fn(|i| {
            let s = f64::from(self.scale_m_s[i]);
            let f = f64::from(self.fine_scale_m_s[i]);
            let v = velocity_ned_m_s[i] - base_ne_m_s.get(i).copied().unwrap_or(0.0);
            let a = if f == s {
                v / s
            } else {
                // f a + c a^3 = v with f, c > 0 has one real root (Cardano).
                let c = s - f;
                let (p, q) = (f / c, -v / c);
                let root = (q * q / 4.0 + p * p * p / 27.0).sqrt();
                (-q / 2.0 + root).cbrt() + (-q / 2.0 - root).cbrt()
            };
            a.clamp(-1.0, 1.0) as f32
        })
    }
}

/// The base velocity of an [`ActionMap`], frame by frame: one per flight, updated with every
/// frame's LVS output before the action of that frame is mapped.
#[derive(Clone, Debug)]
pub struct Feedforward {
    /// The UGV's track for [`ActionBase::UgvTrack`]; none for [`ActionBase::Zero`].
    track: Option<MarkerTrack>,
}

impl Feedforward {
    /// The feedforward of `map` for frames of `camera`, one every `dt_s`.
    pub fn new(map: &ActionMap, camera: Pinhole, dt_s: f64) -> Self {
        let track = match map.base {
            ActionBase::Zero => None,
            ActionBase::UgvTrack => Some(MarkerTrack::new(
                TrackParams {
                    target_speed_limit_m_s: f64::from(map.scale_m_s[0].min(map.scale_m_s[1])),
                    ..TrackParams::default()
                },
                camera,
                dt_s,
            )),
        };
        Self { track }
    }

    /// Forgets the flight.
    pub fn reset(&mut self) {
        if let Some(track) = &mut self.track {
            track.reset();
        }
    }

    /// One frame: its LVS output and what PX4 says of the vehicle.
    pub fn update(&mut self, lvs: &LvsOutput, vehicle: &VehicleState) {
        if let Some(track) = &mut self.track {
            track.update(lvs, vehicle);
        }
    }

    /// The base velocity now, north and east, m/s.
    pub fn velocity_ne_m_s(&self) -> [f32; 2] {
        self.track
            .as_ref()
            .and_then(MarkerTrack::estimate)
            .map_or([0.0; 2], |t| {
                let v = t.target_velocity_ne_m_s;
                [v.x as f32, v.y as f32]
            })
    }
}

/// Three comma-separated speeds, each finite and > 0 (m/s, N, E, D).
fn speeds(key: &str, text: &str) -> Result<[f32; 3], PolicyError> {
    let values: Vec<f32> = text
        .split(',')
        .map(|v| v.trim().parse::<f32>())
        .collect::<Result<_, _>>()
        .map_err(|e| PolicyError::metadata(key, format!("{text:?}: {e}")))?;
    let values: [f32; 3] = values.as_slice().try_into().map_err(|_| {
        PolicyError::metadata(key, format!("{text:?}: expected 3 comma-separated values"))
    })?;
    if !values.iter().all(|v| v.is_finite() && *v > 0.0) {
        return Err(PolicyError::metadata(
            key,
            format!("{text:?}: every scale must be finite and > 0"),
        ));
    }
    Ok(values)
}

fn parse<T: FromStr>(key: &str, text: &str) -> Result<T, PolicyError>
where
    T::Err: Display,
{
    text.parse()
        .map_err(|e| PolicyError::metadata(key, format!("{text:?}: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn contract() -> Contract {
        Contract {
            layout: ObservationLayout::Lvs9AltVel,
            action_scale_m_s: [2.0, 2.0, 1.0],
            action_fine_scale_m_s: [2.0, 2.0, 1.0],
            action_base: ActionBase::Zero,
            control_rate_hz: 30.0,
            camera_width_px: 320,
            camera_height_px: 240,
            camera_fov_deg: 120.0,
            camera_model: "equidistant".to_string(),
            marker_side_m: 0.6,
            provenance: BTreeMap::from([
                ("algo".to_string(), "td3".to_string()),
                ("seed".to_string(), "7".to_string()),
            ]),
        }
    }

    #[test]
    fn contract_round_trips_through_metadata() {
        let c = contract();
        let meta = c.to_metadata();
        assert!(meta.contains(&("landing.action_scale_m_s".into(), "2,2,1".into())));
        assert!(meta.contains(&("landing.layout".into(), "lvs9_alt_vel".into())));
        assert!(meta.contains(&("landing.action_frame".into(), "local_ned".into())));
        assert!(meta.contains(&("provenance.algo".into(), "td3".into())));
        assert_eq!(Contract::from_metadata(&meta).unwrap(), c);
        // A linear map writes no fine scale: files from before the key read as they were.
        assert!(!meta.iter().any(|(k, _)| k == keys::ACTION_FINE_SCALE_M_S));
        let odd = Contract {
            action_scale_m_s: [0.1, 1.0 / 3.0, 2.5e-3],
            action_fine_scale_m_s: [0.05, 1.0 / 3.0, 1e-3],
            action_base: ActionBase::UgvTrack,
            control_rate_hz: 1.0 / 7.0,
            camera_fov_deg: 87.123456789,
            marker_side_m: 0.3,
            ..c
        };
        assert_eq!(Contract::from_metadata(&odd.to_metadata()).unwrap(), odd);
    }

    #[test]
    fn every_missing_or_bad_key_is_named() {
        let meta = contract().to_metadata();
        for key in meta.iter().map(|(k, _)| k.clone()) {
            let without: Vec<_> = meta.iter().filter(|(k, _)| *k != key).cloned().collect();
            if key == keys::CAMERA_MODEL {
                // Files from before the key: trained on the pinhole.
                let older = Contract::from_metadata(&without).unwrap();
                assert_eq!(older.camera_model, "pinhole");
                continue;
            }
            if key.starts_with(keys::PROVENANCE_PREFIX) {
                continue;
            }
            match Contract::from_metadata(&without) {
                Err(PolicyError::Metadata { key: k, reason, .. }) => {
                    assert_eq!(k, key);
                    assert_eq!(reason, "missing");
                }
                other => panic!("{key}: {other:?}"),
            }
        }
        let bad = [
            (keys::LAYOUT, "lvs10"),
            (keys::ACTION_SCALE_M_S, "2,2"),
            (keys::ACTION_SCALE_M_S, "2,x,1"),
            (keys::ACTION_SCALE_M_S, "2,-2,1"),
            (keys::ACTION_FINE_SCALE_M_S, "2,2"),
            (keys::ACTION_FINE_SCALE_M_S, "2,0,1"),
            (keys::ACTION_FINE_SCALE_M_S, "2,3,1"),
            (keys::ACTION_BASE, "velocity"),
            (keys::ACTION_FRAME, "body_frd"),
            (keys::CONTROL_RATE_HZ, "fast"),
            (keys::CONTROL_RATE_HZ, "0"),
            (keys::CAMERA_WIDTH_PX, "-320"),
            (keys::CAMERA_HEIGHT_PX, "0"),
            (keys::CAMERA_FOV_DEG, "180"),
            (keys::CAMERA_MODEL, "fisheye"),
            (keys::MARKER_SIDE_M, "NaN"),
        ];
        for (key, value) in bad {
            let mut meta = meta.clone();
            if !meta.iter().any(|(k, _)| k == key) {
                meta.push((key.to_string(), String::new()));
            }
            let changed: Vec<_> = meta
                .iter()
                .map(|(k, v)| {
                    let v = if k == key {
                        value.to_string()
                    } else {
                        v.clone()
                    };
                    (k.clone(), v)
                })
                .collect();
            match Contract::from_metadata(&changed) {
                Err(e @ PolicyError::Metadata { .. }) => {
                    let msg = e.to_string();
                    assert!(msg.starts_with(&format!("metadata {key}: ")), "{msg}");
                }
                other => panic!("{key}={value}: {other:?}"),
            }
        }
    }

    #[test]
    fn velocity_is_the_clamped_action_times_the_scale_on_its_base() {
        let c = contract();
        assert_eq!(
            c.velocity_ned_m_s([0.5, -0.25, 1.0], [0.0; 2]),
            [1.0, -0.5, 1.0]
        );
        assert_eq!(
            c.velocity_ned_m_s([3.0, -7.0, -1.5], [0.0; 2]),
            [2.0, -2.0, -1.0]
        );
        assert_eq!(
            c.action_map()
                .action_for_velocity_ned_m_s([1.0, -0.5, 3.0], [0.0; 2]),
            [0.5, -0.25, 1.0]
        );
        // North 1.5 + 1, clamped to the scale's 2; east -1 - 0.5; down the action's own.
        let base = [1.5, -1.0];
        assert_eq!(
            c.velocity_ned_m_s([0.5, -0.25, 0.5], base),
            [2.0, -1.5, 0.5]
        );
        assert_eq!(c.velocity_ned_m_s([0.0; 3], base), [1.5, -1.0, 0.0]);
        assert_eq!(
            c.action_map()
                .action_for_velocity_ned_m_s([1.0, -1.5, 0.5], base.map(f64::from)),
            [-0.25, -0.25, 0.5]
        );
    }

    /// A level UAV at 3.5 m over a UGV driving north at 1.5 m/s from 3 m behind it, 10 frames
    /// a second: the marker's pixel in each frame.
    fn ugv_passing_below() -> Vec<(LvsOutput, VehicleState)> {
        let camera = contract().pinhole();
        let f = camera.focal_length_px();
        let vehicle = VehicleState {
            attitude: nalgebra::UnitQuaternion::identity(),
            velocity_ned_m_s: nalgebra::Vector3::zeros(),
            range_m: Some(3.5),
        };
        (0..40)
            .map(|i| {
                let north_m = -3.0 + 0.15 * f64::from(i);
                let row = 119.5 - north_m * f / 3.5;
                (LvsOutput::found_at([159.5, row as f32]), vehicle)
            })
            .collect()
    }

    #[test]
    fn the_ugv_track_base_is_the_ugvs_velocity_within_the_scale_and_zero_is_zero() {
        let track = ActionMap {
            base: ActionBase::UgvTrack,
            ..contract().action_map()
        };
        let slow = ActionMap {
            scale_m_s: [1.0, 1.0, 1.0],
            fine_scale_m_s: [1.0, 1.0, 1.0],
            ..track
        };
        let base = |map: &ActionMap| {
            let mut ff = Feedforward::new(map, contract().pinhole(), 0.1);
            assert_eq!(ff.velocity_ne_m_s(), [0.0; 2], "nothing seen yet");
            for (lvs, vehicle) in ugv_passing_below() {
                ff.update(&lvs, &vehicle);
            }
            let v = ff.velocity_ne_m_s();
            ff.reset();
            assert_eq!(ff.velocity_ne_m_s(), [0.0; 2], "a new flight");
            v
        };
        let [north, east] = base(&track);
        assert!(
            (north - 1.5).abs() < 0.1 && east.abs() < 1e-6,
            "{north} {east}"
        );
        let [north, _] = base(&slow);
        assert!((north - 1.0).abs() < 1e-6, "bounded by the scale: {north}");
        assert_eq!(base(&contract().action_map()), [0.0; 2]);
    }

    #[test]
    fn a_fine_scale_bends_the_map_to_the_full_scale_at_one_and_the_inverse_undoes_it() {
        let c = Contract {
            action_scale_m_s: [5.0, 5.0, 1.0],
            action_fine_scale_m_s: [2.0, 2.0, 1.0],
            ..contract()
        };
        let still = [0.0; 2];
        // 2 a + 3 a^3 north and east, the linear a down.
        assert_eq!(
            c.velocity_ned_m_s([1.0, -1.0, 0.5], still),
            [5.0, -5.0, 0.5]
        );
        assert_eq!(
            c.velocity_ned_m_s([0.5, 0.0, 9.0], still),
            [1.375, 0.0, 1.0]
        );
        let [n, ..] = c.velocity_ned_m_s([0.01, 0.0, 0.0], still);
        assert!((n - 0.02).abs() < 1e-5, "{n}: 2 m/s per unit near zero");
        let map = c.action_map();
        for a in [-1.0, -0.73, -0.2, -1e-3, 0.0, 0.05, 0.4, 0.99] {
            let v = c.velocity_ned_m_s([a, a, a], still).map(f64::from);
            let back = map.action_for_velocity_ned_m_s(v, [0.0; 2]);
            assert!(back.iter().all(|b| (b - a).abs() < 1e-5), "{a}: {back:?}");
        }
        assert_eq!(
            map.action_for_velocity_ned_m_s([9.0, -9.0, 0.0], [0.0; 2]),
            [1.0, -1.0, 0.0]
        );
    }
}
