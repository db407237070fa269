//! Telemetry as PX4 streams it: the message builders (pure functions of the world and the
//! autopilot) and the per-link stream schedule in simulation time, changeable with
//! MAV_CMD_SET_MESSAGE_INTERVAL.

use mavlink::dialects::common::*;
use nalgebra::Vector3;

use crate::autopilot::{Autopilot, LandedState};
use crate::params::Params;
use crate::world::World;

/// The vehicle's home: where the local NED origin is on Earth. Default: PX4 SITL's home.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Home {
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    pub altitude_amsl_m: f64,
}

impl Default for Home {
    fn default() -> Self {
        Self {
            latitude_deg: 47.397_742,
            longitude_deg: 8.545_594,
            altitude_amsl_m: 488.0,
        }
    }
}

/// Mean Earth radius for the local tangent-plane projection, metres.
const EARTH_RADIUS_M: f64 = 6_371_000.0;

impl Home {
    /// Latitude and longitude (degrees) of a local NED position, on the tangent plane at home
    /// (good to millimetres within the few hundred metres of the arena).
    pub fn lat_lon_deg(&self, position_ned_m: &Vector3<f64>) -> (f64, f64) {
        let lat = self.latitude_deg + (position_ned_m.x / EARTH_RADIUS_M).to_degrees();
        let lon = self.longitude_deg
            + (position_ned_m.y / (EARTH_RADIUS_M * self.latitude_deg.to_radians().cos()))
                .to_degrees();
        (lat, lon)
    }
}

/// Message ids (MAVLink common).
pub mod id {
    pub const HEARTBEAT: u32 = 0;
    pub const SYS_STATUS: u32 = 1;
    pub const SYSTEM_TIME: u32 = 2;
    pub const ATTITUDE: u32 = 30;
    pub const ATTITUDE_QUATERNION: u32 = 31;
    pub const LOCAL_POSITION_NED: u32 = 32;
    pub const GLOBAL_POSITION_INT: u32 = 33;
    pub const TIMESYNC: u32 = 111;
    pub const DISTANCE_SENSOR: u32 = 132;
    pub const ALTITUDE: u32 = 141;
    pub const BATTERY_STATUS: u32 = 147;
    pub const AUTOPILOT_VERSION: u32 = 148;
    pub const HOME_POSITION: u32 = 242;
    pub const EXTENDED_SYS_STATE: u32 = 245;
    pub const PROTOCOL_VERSION: u32 = 300;
}

/// PX4's onboard (API/offboard) link rates, Hz.
pub const ONBOARD_RATES_HZ: &[(u32, f64)] = &[
    (id::HEARTBEAT, 1.0),
    (id::TIMESYNC, 10.0),
    (id::ATTITUDE, 100.0),
    (id::ATTITUDE_QUATERNION, 50.0),
    (id::LOCAL_POSITION_NED, 30.0),
    (id::GLOBAL_POSITION_INT, 50.0),
    (id::ALTITUDE, 10.0),
    (id::DISTANCE_SENSOR, 10.0),
    (id::EXTENDED_SYS_STATE, 5.0),
    (id::SYS_STATUS, 5.0),
    (id::HOME_POSITION, 0.5),
    (id::BATTERY_STATUS, 0.5),
    (id::SYSTEM_TIME, 1.0),
];

/// PX4's GCS (normal) link rates, Hz.
pub const GCS_RATES_HZ: &[(u32, f64)] = &[
    (id::HEARTBEAT, 1.0),
    (id::ATTITUDE, 15.0),
    (id::LOCAL_POSITION_NED, 1.0),
    (id::GLOBAL_POSITION_INT, 5.0),
    (id::EXTENDED_SYS_STATE, 1.0),
    (id::SYS_STATUS, 1.0),
    (id::HOME_POSITION, 0.5),
    (id::BATTERY_STATUS, 0.5),
];

/// The UGV's own streams on the GCS link (as system 2), Hz.
pub const UGV_RATES_HZ: &[(u32, f64)] = &[
    (id::HEARTBEAT, 1.0),
    (id::GLOBAL_POSITION_INT, 5.0),
    (id::LOCAL_POSITION_NED, 5.0),
    (id::ATTITUDE, 5.0),
];

#[derive(Debug, Clone, PartialEq)]
struct Stream {
    message_id: u32,
    default_interval_s: f64,
    /// Zero or negative: not streamed.
    interval_s: f64,
    next_s: f64,
}

/// A link's streams and when each is next due, in simulation time.
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule {
    streams: Vec<Stream>,
}

impl Schedule {
    pub fn new(rates_hz: &[(u32, f64)]) -> Self {
        let streams = rates_hz
            .iter()
            .map(|&(message_id, hz)| Stream {
                message_id,
                default_interval_s: 1.0 / hz,
                interval_s: 1.0 / hz,
                next_s: 0.0,
            })
            .collect();
        Self { streams }
    }

    /// The ids due at `t_s`, each advanced to its next slot.
    pub fn due(&mut self, t_s: f64) -> Vec<u32> {
        let mut due = Vec::new();
        for s in self.streams.iter_mut().filter(|s| s.interval_s > 0.0) {
            if t_s >= s.next_s {
                due.push(s.message_id);
                // Keep the phase; after a stall, skip missed slots instead of bursting.
                s.next_s += s.interval_s;
                if s.next_s <= t_s {
                    s.next_s = t_s + s.interval_s;
                }
            }
        }
        due
    }

    /// MAV_CMD_SET_MESSAGE_INTERVAL: `interval_us` < 0 disables, 0 restores the default, > 0
    /// sets the interval. FAILED for HEARTBEAT and for messages this vehicle cannot stream.
    pub fn set_interval(&mut self, message_id: u32, interval_us: f32, t_s: f64) -> MavResult {
        if message_id == id::HEARTBEAT
            || !STREAMABLE.contains(&message_id)
            || !interval_us.is_finite()
        {
            return MavResult::MAV_RESULT_FAILED;
        }
        let index = match self.streams.iter().position(|s| s.message_id == message_id) {
            Some(i) => i,
            None => {
                self.streams.push(Stream {
                    message_id,
                    default_interval_s: 0.0,
                    interval_s: 0.0,
                    next_s: t_s,
                });
                self.streams.len() - 1
            }
        };
        let stream = &mut self.streams[index];
        stream.interval_s = if interval_us < 0.0 {
            0.0
        } else if interval_us == 0.0 {
            stream.default_interval_s
        } else {
            f64::from(interval_us) * 1e-6
        };
        stream.next_s = t_s;
        MavResult::MAV_RESULT_ACCEPTED
    }
}

/// Messages a stream may carry (those `vehicle_message` builds on a schedule).
const STREAMABLE: &[u32] = &[
    id::SYS_STATUS,
    id::SYSTEM_TIME,
    id::ATTITUDE,
    id::ATTITUDE_QUATERNION,
    id::LOCAL_POSITION_NED,
    id::GLOBAL_POSITION_INT,
    id::TIMESYNC,
    id::DISTANCE_SENSOR,
    id::ALTITUDE,
    id::BATTERY_STATUS,
    id::HOME_POSITION,
    id::EXTENDED_SYS_STATE,
];

/// Everything a telemetry message is made of at one instant.
pub struct Snapshot<'a> {
    /// Time since `sitl` started (PX4's boot time), seconds; continuous across episodes.
    pub boot_s: f64,
    /// Wall-clock Unix time, microseconds (SYSTEM_TIME only).
    pub unix_us: u64,
    pub world: &'a World,
    pub autopilot: &'a Autopilot,
    pub params: &'a Params,
    pub home: &'a Home,
}

impl Snapshot<'_> {
    fn boot_ms(&self) -> u32 {
        (self.boot_s * 1e3) as u32
    }
}

/// PX4 v1.15.0 release, encoded as major << 24 | minor << 16 | patch << 8 | 0xFF (release).
const FLIGHT_SW_VERSION: u32 = (1 << 24) | (15 << 16) | 0xFF;
/// Capabilities PX4 announces (MAVLINK2, COMMAND_INT, SET_POSITION_TARGET_LOCAL_NED,
/// PARAM_FLOAT, bytewise param encoding, ...).
const CAPABILITIES: u32 = 0xE8FF;
/// Full 4S pack; the battery is not drained in this stand-in.
const BATTERY_VOLTAGE_MV: u16 = 16_200;

fn sensors() -> MavSysStatusSensor {
    MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_MAG
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_GPS
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_LASER_POSITION
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_YAW_POSITION
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
        | MavSysStatusSensor::MAV_SYS_STATUS_AHRS
        | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_BATTERY
}

/// The UAV's HEARTBEAT, as PX4 encodes it.
pub fn heartbeat(autopilot: &Autopilot) -> MavMessage {
    let mode = autopilot.mode();
    let armed_flag = if autopilot.armed() { 128 } else { 0 };
    let system_status = match (autopilot.armed(), autopilot.failsafe()) {
        (true, true) => MavState::MAV_STATE_CRITICAL,
        (true, false) => MavState::MAV_STATE_ACTIVE,
        (false, _) => MavState::MAV_STATE_STANDBY,
    };
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: mode.custom_mode().to_u32(),
        mavtype: MavType::MAV_TYPE_QUADROTOR,
        autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
        base_mode: MavModeFlag::from_bits_truncate(mode.base_mode() | armed_flag),
        system_status,
        mavlink_version: 3,
    })
}

/// The UAV's message `message_id` now, or None for a message it does not produce.
// PROTOCOL_VERSION is deprecated in MAVLink but PX4 still serves it on request.
#[allow(deprecated)]
pub fn vehicle_message(message_id: u32, s: &Snapshot) -> Option<MavMessage> {
    let uav = s.world.uav_estimate();
    let p = uav.position_ned_m;
    let v = uav.velocity_ned_m_s;
    let (roll, pitch, yaw) = uav.attitude.euler_angles();
    let w = uav.angular_velocity_frd_rad_s;
    let altitude_m = -p.z;
    let range_m = s.world.rangefinder_m();
    Some(match message_id {
        id::HEARTBEAT => heartbeat(s.autopilot),
        id::SYS_STATUS => {
            let mut health = sensors();
            if s.autopilot.can_arm(s.world.t_s(), s.params) {
                health |= MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK;
            }
            MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                onboard_control_sensors_present: sensors()
                    | MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK,
                onboard_control_sensors_enabled: sensors()
                    | MavSysStatusSensor::MAV_SYS_STATUS_PREARM_CHECK,
                onboard_control_sensors_health: health,
                voltage_battery: BATTERY_VOLTAGE_MV,
                current_battery: -1,
                battery_remaining: 100,
                ..SYS_STATUS_DATA::DEFAULT
            })
        }
        id::SYSTEM_TIME => MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
            time_unix_usec: s.unix_us,
            time_boot_ms: s.boot_ms(),
        }),
        id::ATTITUDE => MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: s.boot_ms(),
            roll: roll as f32,
            pitch: pitch as f32,
            yaw: yaw as f32,
            rollspeed: w.x as f32,
            pitchspeed: w.y as f32,
            yawspeed: w.z as f32,
        }),
        id::ATTITUDE_QUATERNION => {
            let q = uav.attitude.quaternion();
            MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                time_boot_ms: s.boot_ms(),
                q1: q.w as f32,
                q2: q.i as f32,
                q3: q.j as f32,
                q4: q.k as f32,
                rollspeed: w.x as f32,
                pitchspeed: w.y as f32,
                yawspeed: w.z as f32,
                repr_offset_q: [0.0; 4],
            })
        }
        id::LOCAL_POSITION_NED => local_position(s.boot_ms(), &p, &v),
        id::GLOBAL_POSITION_INT => global_position(s, &p, &v, yaw),
        id::TIMESYNC => MavMessage::TIMESYNC(TIMESYNC_DATA {
            tc1: 0,
            ts1: (s.boot_s * 1e9) as i64,
            target_system: 0,
            target_component: 0,
        }),
        id::DISTANCE_SENSOR => {
            const MIN_CM: u16 = 8;
            const MAX_CM: u16 = 1500;
            let (current_cm, quality) = match range_m {
                Some(r) => (
                    (r * 100.0)
                        .round()
                        .clamp(f64::from(MIN_CM), f64::from(MAX_CM)) as u16,
                    100,
                ),
                None => (MAX_CM, 1),
            };
            MavMessage::DISTANCE_SENSOR(DISTANCE_SENSOR_DATA {
                time_boot_ms: s.boot_ms(),
                min_distance: MIN_CM,
                max_distance: MAX_CM,
                current_distance: current_cm,
                mavtype: MavDistanceSensor::MAV_DISTANCE_SENSOR_LASER,
                id: 0,
                orientation: MavSensorOrientation::MAV_SENSOR_ROTATION_PITCH_270,
                covariance: 0,
                signal_quality: quality,
                ..DISTANCE_SENSOR_DATA::DEFAULT
            })
        }
        id::ALTITUDE => MavMessage::ALTITUDE(ALTITUDE_DATA {
            time_usec: (s.boot_s * 1e6) as u64,
            altitude_monotonic: (s.home.altitude_amsl_m + altitude_m) as f32,
            altitude_amsl: (s.home.altitude_amsl_m + altitude_m) as f32,
            altitude_local: altitude_m as f32,
            altitude_relative: altitude_m as f32,
            altitude_terrain: f32::NAN,
            bottom_clearance: range_m.map_or(f32::NAN, |r| r as f32),
        }),
        id::BATTERY_STATUS => {
            let mut voltages = [u16::MAX; 10];
            voltages[0] = BATTERY_VOLTAGE_MV;
            MavMessage::BATTERY_STATUS(BATTERY_STATUS_DATA {
                temperature: i16::MAX,
                voltages,
                current_battery: -1,
                battery_function: MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL,
                mavtype: MavBatteryType::MAV_BATTERY_TYPE_LIPO,
                battery_remaining: 100,
                charge_state: MavBatteryChargeState::MAV_BATTERY_CHARGE_STATE_OK,
                ..BATTERY_STATUS_DATA::DEFAULT
            })
        }
        id::HOME_POSITION => MavMessage::HOME_POSITION(HOME_POSITION_DATA {
            latitude: (s.home.latitude_deg * 1e7).round() as i32,
            longitude: (s.home.longitude_deg * 1e7).round() as i32,
            altitude: (s.home.altitude_amsl_m * 1e3).round() as i32,
            q: [1.0, 0.0, 0.0, 0.0],
            time_usec: (s.boot_s * 1e6) as u64,
            ..HOME_POSITION_DATA::DEFAULT
        }),
        id::EXTENDED_SYS_STATE => MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
            landed_state: match s.autopilot.landed_state() {
                LandedState::OnGround => MavLandedState::MAV_LANDED_STATE_ON_GROUND,
                LandedState::InAir => MavLandedState::MAV_LANDED_STATE_IN_AIR,
                LandedState::Takeoff => MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                LandedState::Landing => MavLandedState::MAV_LANDED_STATE_LANDING,
            },
        }),
        id::AUTOPILOT_VERSION => MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
            capabilities: MavProtocolCapability::from_bits_truncate(CAPABILITIES as u64),
            flight_sw_version: FLIGHT_SW_VERSION,
            uid: 0x5349_544c_0000_0001,
            ..AUTOPILOT_VERSION_DATA::DEFAULT
        }),
        id::PROTOCOL_VERSION => MavMessage::PROTOCOL_VERSION(PROTOCOL_VERSION_DATA {
            version: 200,
            min_version: 100,
            max_version: 200,
            spec_version_hash: [0; 8],
            library_version_hash: [0; 8],
        }),
        _ => return None,
    })
}

/// The UGV's message `message_id` now (it is MAVLink system 2 on the GCS link).
pub fn ugv_message(message_id: u32, s: &Snapshot) -> Option<MavMessage> {
    let ugv = s.world.ugv();
    let p = ugv.position_ned_m;
    let v = ugv.velocity_ned_m_s();
    Some(match message_id {
        id::HEARTBEAT => {
            let driving = s.world.ugv_started();
            MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_GROUND_ROVER,
                autopilot: MavAutopilot::MAV_AUTOPILOT_GENERIC,
                base_mode: MavModeFlag::from_bits_truncate(4 | 8 | if driving { 128 } else { 0 }),
                system_status: if driving {
                    MavState::MAV_STATE_ACTIVE
                } else {
                    MavState::MAV_STATE_STANDBY
                },
                mavlink_version: 3,
            })
        }
        id::GLOBAL_POSITION_INT => global_position(s, &p, &v, ugv.heading_rad),
        id::LOCAL_POSITION_NED => local_position(s.boot_ms(), &p, &v),
        id::ATTITUDE => MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: s.boot_ms(),
            yaw: ugv.heading_rad as f32,
            yawspeed: ugv.turn_rate_rad_s as f32,
            ..ATTITUDE_DATA::DEFAULT
        }),
        _ => return None,
    })
}

fn local_position(boot_ms: u32, p: &Vector3<f64>, v: &Vector3<f64>) -> MavMessage {
    MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
        time_boot_ms: boot_ms,
        x: p.x as f32,
        y: p.y as f32,
        z: p.z as f32,
        vx: v.x as f32,
        vy: v.y as f32,
        vz: v.z as f32,
    })
}

fn global_position(s: &Snapshot, p: &Vector3<f64>, v: &Vector3<f64>, yaw_rad: f64) -> MavMessage {
    let (lat, lon) = s.home.lat_lon_deg(p);
    MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
        time_boot_ms: s.boot_ms(),
        lat: (lat * 1e7).round() as i32,
        lon: (lon * 1e7).round() as i32,
        alt: ((s.home.altitude_amsl_m - p.z) * 1e3).round() as i32,
        relative_alt: (-p.z * 1e3).round() as i32,
        vx: (v.x * 100.0).round() as i16,
        vy: (v.y * 100.0).round() as i16,
        vz: (v.z * 100.0).round() as i16,
        hdg: (yaw_rad.to_degrees().rem_euclid(360.0) * 100.0).round() as u16 % 36000,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_streams_at_the_configured_rates() {
        let mut schedule = Schedule::new(ONBOARD_RATES_HZ);
        let dt_s = 0.004;
        let mut counts = std::collections::HashMap::new();
        for step in 0..2500 {
            for id in schedule.due(step as f64 * dt_s) {
                *counts.entry(id).or_insert(0) += 1;
            }
        }
        // 10 s of simulation.
        assert_eq!(counts[&id::HEARTBEAT], 10);
        assert_eq!(counts[&id::ATTITUDE], 1000);
        assert_eq!(counts[&id::LOCAL_POSITION_NED], 300);
        assert_eq!(counts[&id::HOME_POSITION], 5);
    }

    #[test]
    fn set_message_interval_changes_disables_restores_and_refuses() {
        let mut schedule = Schedule::new(GCS_RATES_HZ);
        assert_eq!(
            schedule.set_interval(id::ATTITUDE, 100_000.0, 0.0),
            MavResult::MAV_RESULT_ACCEPTED
        );
        let count = |schedule: &mut Schedule, from: usize| {
            (from..from + 250)
                .filter(|i| schedule.due(*i as f64 * 0.004).contains(&id::ATTITUDE))
                .count()
        };
        assert_eq!(count(&mut schedule, 0), 10, "10 Hz for 1 s");
        schedule.set_interval(id::ATTITUDE, -1.0, 1.0);
        assert_eq!(count(&mut schedule, 250), 0);
        schedule.set_interval(id::ATTITUDE, 0.0, 2.0);
        assert_eq!(
            count(&mut schedule, 500),
            15,
            "default 15 Hz on the GCS link"
        );
        assert_eq!(
            schedule.set_interval(id::ALTITUDE, 1e6, 3.0),
            MavResult::MAV_RESULT_ACCEPTED,
            "adds a stream"
        );
        assert_eq!(
            schedule.set_interval(id::HEARTBEAT, 1e6, 3.0),
            MavResult::MAV_RESULT_FAILED
        );
        assert_eq!(
            schedule.set_interval(9999, 1e6, 3.0),
            MavResult::MAV_RESULT_FAILED
        );
    }

    #[test]
    fn home_projection_is_metric() {
        let home = Home::default();
        let (lat, lon) = home.lat_lon_deg(&Vector3::new(111.0, 0.0, 0.0));
        assert!((lat - home.latitude_deg - 111.0 / 111_194.9).abs() < 1e-6);
        assert_eq!(lon, home.longitude_deg);
    }
}
