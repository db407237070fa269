//! The telemetry cache: the newest value of each autopilot message the flight logic reads, and
//! PX4's flight modes as its HEARTBEAT carries them (MAVSDK's telemetry plugin in small).

use lvs::track::VehicleState;
use mavlink::dialects::common::*;
use mavwire::px4::{self, CustomMode};
use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;

/// HEARTBEAT.base_mode bit: armed.
const SAFETY_ARMED: u8 = 128;

/// PX4's flight modes as HEARTBEAT.custom_mode carries them (main << 16 | sub << 24).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Px4Mode {
    Manual,
    Altctl,
    Posctl,
    /// AUTO.LOITER.
    Hold,
    Takeoff,
    Land,
    /// AUTO.RTL.
    Return,
    Mission,
    Offboard,
    /// Any other (main, sub).
    Other(u8, u8),
}

impl Px4Mode {
    pub fn from_custom_mode(custom_mode: u32) -> Self {
        use px4::{auto_sub_mode as sub, main_mode as main};
        let mode = CustomMode::from_u32(custom_mode);
        match (mode.main, mode.sub) {
            (main::MANUAL, _) => Self::Manual,
            (main::ALTCTL, _) => Self::Altctl,
            (main::POSCTL, _) => Self::Posctl,
            (main::AUTO, sub::TAKEOFF) => Self::Takeoff,
            (main::AUTO, sub::LOITER) => Self::Hold,
            (main::AUTO, sub::MISSION) => Self::Mission,
            (main::AUTO, sub::RTL) => Self::Return,
            (main::AUTO, sub::LAND) => Self::Land,
            (main::OFFBOARD, _) => Self::Offboard,
            (main, sub) => Self::Other(main, sub),
        }
    }

    /// The custom mode MAV_CMD_DO_SET_MODE asks for.
    pub fn custom_mode(self) -> CustomMode {
        use px4::{auto_sub_mode as sub, main_mode as main};
        let (main, sub) = match self {
            Self::Manual => (main::MANUAL, 0),
            Self::Altctl => (main::ALTCTL, 0),
            Self::Posctl => (main::POSCTL, 0),
            Self::Takeoff => (main::AUTO, sub::TAKEOFF),
            Self::Hold => (main::AUTO, sub::LOITER),
            Self::Mission => (main::AUTO, sub::MISSION),
            Self::Return => (main::AUTO, sub::RTL),
            Self::Land => (main::AUTO, sub::LAND),
            Self::Offboard => (main::OFFBOARD, 0),
            Self::Other(main, sub) => (main, sub),
        };
        CustomMode { main, sub }
    }
}

/// The autopilot's last HEARTBEAT.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AutopilotHeartbeat {
    pub mode: Px4Mode,
    pub armed: bool,
    pub system_status: MavState,
}

/// The two telemetry streams the observation reads besides the attitude, one `T` each.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct Streams<T> {
    pub distance_sensor: T,
    pub local_position_ned: T,
}

/// The newest value of each message the flight logic reads.
#[derive(Debug, Clone, Default)]
pub struct Telemetry {
    pub heartbeat: Option<AutopilotHeartbeat>,
    pub landed_state: Option<MavLandedState>,
    pub local_position: Option<LOCAL_POSITION_NED_DATA>,
    /// Rangefinder distance, metres (DISTANCE_SENSOR.current_distance / 100); None while it
    /// reads out of range (at max_distance or signal_quality 1, "invalid", as `sitl` sends it).
    pub range_m: Option<f32>,
    pub attitude: Option<ATTITUDE_DATA>,
    pub global_position: Option<GLOBAL_POSITION_INT_DATA>,
    /// The autopilot's boot time from its newest timestamped message, seconds: the clock of the
    /// flight logic's timers (the simulation's time under `sitl`, as the camera frames').
    pub autopilot_time_s: Option<f64>,
    /// Messages received of each stream.
    pub received: Streams<u64>,
    /// HEARTBEATs received.
    pub heartbeats_received: u64,
}

impl Telemetry {
    /// The vehicle as the observation needs it (level and still for what has not arrived).
    pub fn vehicle(&self) -> VehicleState {
        VehicleState {
            attitude: self
                .attitude
                .as_ref()
                .map_or(UnitQuaternion::identity(), |a| {
                    UnitQuaternion::from_euler_angles(a.roll.into(), a.pitch.into(), a.yaw.into())
                }),
            velocity_ned_m_s: self.local_position.as_ref().map_or(Vector3::zeros(), |p| {
                Vector3::new(p.vx.into(), p.vy.into(), p.vz.into())
            }),
            range_m: self.range_m.map(f64::from),
        }
    }

    fn note_boot_ms(&mut self, time_boot_ms: u32) {
        let t_s = f64::from(time_boot_ms) / 1000.0;
        self.autopilot_time_s = Some(self.autopilot_time_s.map_or(t_s, |old| old.max(t_s)));
    }

    /// Updates the cache from one message of the autopilot.
    pub fn update(&mut self, message: &MavMessage) {
        match message {
            MavMessage::HEARTBEAT(h) => {
                self.heartbeats_received += 1;
                self.heartbeat = Some(AutopilotHeartbeat {
                    mode: Px4Mode::from_custom_mode(h.custom_mode),
                    armed: h.base_mode.bits() & SAFETY_ARMED != 0,
                    system_status: h.system_status,
                })
            }
            MavMessage::EXTENDED_SYS_STATE(s) => self.landed_state = Some(s.landed_state),
            MavMessage::LOCAL_POSITION_NED(p) => {
                self.note_boot_ms(p.time_boot_ms);
                self.received.local_position_ned += 1;
                self.local_position = Some(p.clone());
            }
            MavMessage::DISTANCE_SENSOR(d) => {
                self.note_boot_ms(d.time_boot_ms);
                self.received.distance_sensor += 1;
                let valid = d.current_distance < d.max_distance && d.signal_quality != 1;
                self.range_m = valid.then(|| f32::from(d.current_distance) / 100.0);
            }
            MavMessage::ATTITUDE(a) => {
                self.note_boot_ms(a.time_boot_ms);
                self.attitude = Some(a.clone());
            }
            MavMessage::GLOBAL_POSITION_INT(g) => {
                self.note_boot_ms(g.time_boot_ms);
                self.global_position = Some(g.clone());
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn px4_modes_round_trip_through_custom_mode() {
        for mode in [
            Px4Mode::Posctl,
            Px4Mode::Hold,
            Px4Mode::Takeoff,
            Px4Mode::Land,
            Px4Mode::Return,
            Px4Mode::Offboard,
        ] {
            assert_eq!(Px4Mode::from_custom_mode(mode.custom_mode().to_u32()), mode);
        }
        assert_eq!(Px4Mode::from_custom_mode(0x0304_0000), Px4Mode::Hold);
        assert_eq!(Px4Mode::from_custom_mode(393_216), Px4Mode::Offboard);
    }

    #[test]
    fn an_out_of_range_rangefinder_reads_as_no_range_and_time_never_goes_back() {
        let mut t = Telemetry::default();
        let distance = |current_distance, time_boot_ms| {
            MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
                time_boot_ms,
                current_distance,
                max_distance: 800,
                signal_quality: 100,
                ..DISTANCE_SENSOR_DATA::DEFAULT
            })
        };
        t.update(&distance(250, 2_000));
        assert_eq!(t.range_m, Some(2.5));
        assert_eq!(t.vehicle().range_m, Some(2.5f32.into()));
        t.update(&distance(800, 1_500));
        assert_eq!(t.range_m, None, "at max_distance: out of range");
        assert_eq!(
            t.autopilot_time_s,
            Some(2.0),
            "an older timestamp does not rewind"
        );
    }
}
