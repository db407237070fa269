//! PX4's side of the protocol as both programs need it: its component ids, its custom flight
//! modes (`px4_custom_mode.h`, carried in HEARTBEAT.custom_mode and asked for with
//! MAV_CMD_DO_SET_MODE), the magic number that forces an arm or disarm, and the wall clock
//! that signing timestamps and tlogs use. One home, so sitl and the companion cannot disagree.

use std::time::{SystemTime, UNIX_EPOCH};

/// MAV_COMP_ID_AUTOPILOT1: PX4's component.
pub const AUTOPILOT_COMPONENT_ID: u8 = 1;
/// MAV_COMP_ID_ONBOARD_COMPUTER: the companion's.
pub const ONBOARD_COMPUTER_COMPONENT_ID: u8 = 191;
/// MAV_CMD_COMPONENT_ARM_DISARM param 2 that forces the action (PX4's commander: disarm in
/// the air, arm despite failed checks).
pub const FORCE_ARM_DISARM_MAGIC: f32 = 21196.0;

/// PX4's main modes (`PX4_CUSTOM_MAIN_MODE_*`).
pub mod main_mode {
    pub const MANUAL: u8 = 1;
    pub const ALTCTL: u8 = 2;
    pub const POSCTL: u8 = 3;
    pub const AUTO: u8 = 4;
    pub const OFFBOARD: u8 = 6;
}

/// PX4's AUTO sub modes (`PX4_CUSTOM_SUB_MODE_AUTO_*`).
pub mod auto_sub_mode {
    pub const TAKEOFF: u8 = 2;
    pub const LOITER: u8 = 3;
    pub const MISSION: u8 = 4;
    pub const RTL: u8 = 5;
    pub const LAND: u8 = 6;
}

/// A PX4 custom mode: HEARTBEAT.custom_mode is `main << 16 | sub << 24`; DO_SET_MODE takes
/// them as params 2 and 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CustomMode {
    /// The main mode ([`main_mode`]).
    pub main: u8,
    /// The sub mode ([`auto_sub_mode`] under AUTO; 0 otherwise).
    pub sub: u8,
}

impl CustomMode {
    /// From HEARTBEAT.custom_mode or SET_MODE.custom_mode.
    pub fn from_u32(custom_mode: u32) -> Self {
        Self {
            main: ((custom_mode >> 16) & 0xFF) as u8,
            sub: ((custom_mode >> 24) & 0xFF) as u8,
        }
    }

    /// As HEARTBEAT.custom_mode.
    pub fn to_u32(self) -> u32 {
        (u32::from(self.main) << 16) | (u32::from(self.sub) << 24)
    }
}

/// Microseconds since the Unix epoch (0 on a clock before it): the time base of MAVLink
/// signing timestamps and tlog records.
pub fn unix_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn custom_modes_have_px4s_bit_layout() {
        let offboard = CustomMode {
            main: main_mode::OFFBOARD,
            sub: 0,
        };
        assert_eq!(offboard.to_u32(), 393_216);
        let land = CustomMode {
            main: main_mode::AUTO,
            sub: auto_sub_mode::LAND,
        };
        assert_eq!(land.to_u32(), 0x0604_0000);
        for mode in [offboard, land] {
            assert_eq!(CustomMode::from_u32(mode.to_u32()), mode);
        }
        // The low 16 bits (unused by PX4) do not change the mode.
        assert_eq!(CustomMode::from_u32(0x0604_ABCD), land);
    }
}
