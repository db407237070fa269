//! The PX4 commander and navigator as pure logic: flight modes, arming and its denials, the land
//! detector and auto-disarm, offboard signal tracking and its loss failsafe, and the setpoint
//! each mode flies. Time is simulation time passed in; no I/O.

use mavlink::dialects::common::{
    MavFrame, MavResult, MavSeverity, PositionTargetTypemask as Mask,
    SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use mavwire::px4::{auto_sub_mode as sub, main_mode as main, CustomMode};
use nalgebra::{Rotation3, Vector3};

use crate::params::{Param, Params};
use crate::world::{Contact, TrajectorySetpoint, UavState, World};

/// The land detector reports landed after the gear has touched for this long, seconds.
const LAND_DETECT_S: f64 = 0.5;
/// PX4 adds the motor spool-up time (COM_SPOOLUP_TIME) to COM_DISARM_PRFLT, seconds.
const SPOOLUP_S: f64 = 1.0;
/// Takeoff is complete (and Hold starts) within this distance of the target altitude, metres.
const TAKEOFF_ALT_ACCEPT_M: f64 = 0.2;
/// Return mode's horizontal cruise speed (PX4 MPC_XY_CRUISE), m/s.
const XY_CRUISE_M_S: f64 = 5.0;
/// Return mode is over home within this horizontal distance, metres (PX4 NAV_ACC_RAD).
const NAV_ACC_RAD_M: f64 = 2.0;
/// Return and Land descend at MPC_Z_VEL_MAX_DN above this altitude and at MPC_LAND_SPEED below
/// it (PX4 MPC_LAND_ALT1, simplified from PX4's interpolation between ALT1 and ALT2), metres.
const LAND_ALT1_M: f64 = 10.0;
/// Gravity, m/s^2: an acceleration setpoint of +g down asks for zero thrust, which the
/// controller clamps to idle (MPC_THR_MIN), as PX4 does on the ground.
const GRAVITY_M_S2: f64 = 9.80665;

/// The flight modes the stand-in flies, as PX4 names them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FlightMode {
    /// AUTO.LOITER, "Hold": the boot mode.
    Hold,
    /// AUTO.TAKEOFF.
    Takeoff,
    /// AUTO.LAND.
    Land,
    /// AUTO.RTL, "Return".
    Rtl,
    /// OFFBOARD.
    Offboard,
    /// POSCTL, flown with centred sticks (there is no RC): holds position.
    Posctl,
}

impl FlightMode {
    /// From PX4's custom mode; None for modes this stand-in does not fly.
    pub fn from_px4(mode: CustomMode) -> Option<Self> {
        match (mode.main, mode.sub) {
            (main::AUTO, sub::LOITER) => Some(Self::Hold),
            (main::AUTO, sub::TAKEOFF) => Some(Self::Takeoff),
            (main::AUTO, sub::LAND) => Some(Self::Land),
            (main::AUTO, sub::RTL) => Some(Self::Rtl),
            (main::OFFBOARD, _) => Some(Self::Offboard),
            (main::POSCTL, 0) => Some(Self::Posctl),
            _ => None,
        }
    }

    /// PX4's custom mode of this one (HEARTBEAT.custom_mode: `.to_u32()`).
    pub fn custom_mode(self) -> CustomMode {
        let (main, sub) = match self {
            Self::Hold => (main::AUTO, sub::LOITER),
            Self::Takeoff => (main::AUTO, sub::TAKEOFF),
            Self::Land => (main::AUTO, sub::LAND),
            Self::Rtl => (main::AUTO, sub::RTL),
            Self::Offboard => (main::OFFBOARD, 0),
            Self::Posctl => (main::POSCTL, 0),
        };
        CustomMode { main, sub }
    }

    /// HEARTBEAT.base_mode without the armed bit: CUSTOM_MODE_ENABLED always; the auto modes
    /// add AUTO | GUIDED | STABILIZE, POSCTL adds MANUAL_INPUT | STABILIZE.
    pub fn base_mode(self) -> u8 {
        const CUSTOM: u8 = 1;
        const AUTO_GUIDED_STABILIZE: u8 = 4 | 8 | 16;
        const MANUAL_STABILIZE: u8 = 64 | 16;
        match self {
            Self::Hold | Self::Takeoff | Self::Land | Self::Rtl => CUSTOM | AUTO_GUIDED_STABILIZE,
            Self::Offboard => CUSTOM | 16,
            Self::Posctl => CUSTOM | MANUAL_STABILIZE,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Hold => "AUTO.LOITER",
            Self::Takeoff => "AUTO.TAKEOFF",
            Self::Land => "AUTO.LAND",
            Self::Rtl => "AUTO.RTL",
            Self::Offboard => "OFFBOARD",
            Self::Posctl => "POSCTL",
        }
    }
}

/// What the autopilot sees of the vehicle each step.
#[derive(Debug, Clone, Copy)]
pub struct VehicleView<'a> {
    pub t_s: f64,
    pub estimate: &'a UavState,
    pub contact: Contact,
}

impl<'a> VehicleView<'a> {
    /// What the autopilot sees of `world` now: the state estimate, not the truth.
    pub fn of(world: &'a World) -> Self {
        Self {
            t_s: world.t_s(),
            estimate: world.uav_estimate(),
            contact: world.contact(),
        }
    }
}

/// PX4's landed states, as EXTENDED_SYS_STATE reports them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LandedState {
    OnGround,
    InAir,
    Takeoff,
    Landing,
}

/// Return mode's phases.
#[derive(Debug, Clone, Copy, PartialEq)]
enum RtlPhase {
    Climb,
    Return { speed_m_s: f64 },
    Descend,
}

/// The commander + navigator.
#[derive(Debug, Clone)]
pub struct Autopilot {
    mode: FlightMode,
    armed: bool,
    armed_at_s: f64,
    took_off_since_arming: bool,
    landed: bool,
    contact_since_s: Option<f64>,
    offboard_setpoint: Option<TrajectorySetpoint>,
    offboard_last_s: f64,
    failsafe: bool,
    /// Where Hold, Land and Takeoff keep the vehicle horizontally, and the heading they hold.
    hold_position_ned_m: Vector3<f64>,
    hold_yaw_rad: f64,
    /// Takeoff target altitude above home, and the climbing altitude setpoint.
    takeoff_alt_m: f64,
    takeoff_ramp_alt_m: f64,
    rtl_phase: RtlPhase,
    /// SITL multiplies COM_OF_LOSS_T by the speed factor (wall-clock senders, sim-time judge).
    speed_factor: f64,
    notices: Vec<(MavSeverity, String)>,
}

impl Autopilot {
    /// Boots disarmed in Hold, on the ground.
    pub fn new(speed_factor: f64) -> Self {
        Self {
            mode: FlightMode::Hold,
            armed: false,
            armed_at_s: 0.0,
            took_off_since_arming: false,
            landed: true,
            contact_since_s: Some(0.0),
            offboard_setpoint: None,
            offboard_last_s: f64::NEG_INFINITY,
            failsafe: false,
            hold_position_ned_m: Vector3::zeros(),
            hold_yaw_rad: 0.0,
            takeoff_alt_m: 0.0,
            takeoff_ramp_alt_m: 0.0,
            rtl_phase: RtlPhase::Climb,
            speed_factor,
            notices: Vec::new(),
        }
    }

    pub fn mode(&self) -> FlightMode {
        self.mode
    }
    pub fn armed(&self) -> bool {
        self.armed
    }
    pub fn landed(&self) -> bool {
        self.landed
    }
    pub fn failsafe(&self) -> bool {
        self.failsafe
    }

    /// STATUSTEXTs the autopilot wants to say since the last call.
    pub fn take_notices(&mut self) -> Vec<(MavSeverity, String)> {
        std::mem::take(&mut self.notices)
    }

    fn critical(&mut self, text: &str) {
        self.notices
            .push((MavSeverity::MAV_SEVERITY_CRITICAL, text.to_string()));
    }

    fn offboard_signal_fresh(&self, t_s: f64, params: &Params) -> bool {
        let timeout_s = params.get(Param::ComOfLossT) * self.speed_factor;
        self.offboard_setpoint.is_some() && t_s - self.offboard_last_s <= timeout_s
    }

    /// Whether arming would be allowed in the current mode (SYS_STATUS prearm bit).
    pub fn can_arm(&self, t_s: f64, params: &Params) -> bool {
        self.arming_denial(t_s, params).is_none()
    }

    fn arming_denial(&self, t_s: f64, params: &Params) -> Option<&'static str> {
        match self.mode {
            FlightMode::Land | FlightMode::Rtl => Some("Arming denied: not allowed in this mode"),
            FlightMode::Offboard if !self.offboard_signal_fresh(t_s, params) => {
                Some("Arming denied: no offboard signal")
            }
            _ => None,
        }
    }

    pub fn landed_state(&self) -> LandedState {
        if self.landed {
            LandedState::OnGround
        } else {
            match (self.mode, self.rtl_phase) {
                (FlightMode::Takeoff, _) => LandedState::Takeoff,
                (FlightMode::Land, _) | (FlightMode::Rtl, RtlPhase::Descend) => {
                    LandedState::Landing
                }
                _ => LandedState::InAir,
            }
        }
    }

    /// MAV_CMD_COMPONENT_ARM_DISARM. `force` is param2 == 21196.
    pub fn arm_disarm(
        &mut self,
        arm: bool,
        force: bool,
        view: &VehicleView,
        params: &Params,
    ) -> MavResult {
        if arm {
            if self.armed {
                return MavResult::MAV_RESULT_ACCEPTED;
            }
            // Preflight checks still run for MAVLink commands, even forced ones.
            if let Some(why) = self.arming_denial(view.t_s, params) {
                self.critical(why);
                return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
            }
            self.armed = true;
            self.armed_at_s = view.t_s;
            self.took_off_since_arming = false;
            // Hold and Takeoff start from where the vehicle stands now.
            self.hold_position_ned_m = view.estimate.position_ned_m;
            self.takeoff_ramp_alt_m = -view.estimate.position_ned_m.z;
            MavResult::MAV_RESULT_ACCEPTED
        } else {
            if !self.armed {
                return MavResult::MAV_RESULT_ACCEPTED;
            }
            if !self.landed && !force {
                self.critical("Disarming denied: not landed");
                return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
            }
            self.disarm();
            MavResult::MAV_RESULT_ACCEPTED
        }
    }

    fn disarm(&mut self) {
        self.armed = false;
        self.failsafe = false;
    }

    /// MAV_CMD_DO_SET_MODE / SET_MODE with a mode this stand-in flies. Disarmed, every change is
    /// accepted; armed, OFFBOARD without a fresh setpoint stream is TEMPORARILY_REJECTED.
    pub fn set_mode(&mut self, mode: FlightMode, view: &VehicleView, params: &Params) -> MavResult {
        if self.armed
            && mode == FlightMode::Offboard
            && !self.offboard_signal_fresh(view.t_s, params)
        {
            self.critical("Switching to OFFBOARD is currently not available");
            return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
        }
        self.enter_mode(mode, view, params);
        MavResult::MAV_RESULT_ACCEPTED
    }

    /// MAV_CMD_NAV_TAKEOFF: `target_amsl_m` is param 7 (NaN: current altitude + MIS_TAKEOFF_ALT);
    /// `home_amsl_m` converts it to an altitude above home. A target below the current altitude
    /// gives no climb.
    pub fn takeoff(
        &mut self,
        target_amsl_m: f64,
        home_amsl_m: f64,
        view: &VehicleView,
        params: &Params,
    ) -> MavResult {
        let current_alt_m = -view.estimate.position_ned_m.z;
        let target_alt_m = if target_amsl_m.is_finite() {
            target_amsl_m - home_amsl_m
        } else {
            current_alt_m + params.get(Param::MisTakeoffAlt)
        };
        self.enter_mode(FlightMode::Takeoff, view, params);
        self.takeoff_alt_m = target_alt_m.max(current_alt_m);
        MavResult::MAV_RESULT_ACCEPTED
    }

    fn enter_mode(&mut self, mode: FlightMode, view: &VehicleView, params: &Params) {
        let position = view.estimate.position_ned_m;
        let (_, _, yaw_rad) = view.estimate.attitude.euler_angles();
        if mode != self.mode {
            self.notices.push((
                MavSeverity::MAV_SEVERITY_INFO,
                format!("Mode: {}", mode.name()),
            ));
        }
        self.mode = mode;
        self.hold_position_ned_m = position;
        self.hold_yaw_rad = yaw_rad;
        match mode {
            FlightMode::Takeoff => {
                self.takeoff_alt_m = -position.z + params.get(Param::MisTakeoffAlt);
                self.takeoff_ramp_alt_m = -position.z;
            }
            FlightMode::Rtl => self.rtl_phase = RtlPhase::Climb,
            _ => {}
        }
    }

    /// SET_POSITION_TARGET_LOCAL_NED addressed to this vehicle: a valid one refreshes the
    /// offboard signal (in any mode) and becomes the offboard setpoint. Frames other than
    /// LOCAL_NED and BODY_NED are refused with the STATUSTEXT PX4 sends.
    pub fn on_position_target(
        &mut self,
        msg: &SET_POSITION_TARGET_LOCAL_NED_DATA,
        view: &VehicleView,
    ) -> Result<(), String> {
        let setpoint = decode_position_target(msg, view.estimate)?;
        self.offboard_setpoint = Some(setpoint);
        self.offboard_last_s = view.t_s;
        Ok(())
    }

    /// One step of commander and navigator: the land detector, auto-disarm, the offboard loss
    /// failsafe; returns the setpoint to fly and whether the motors run.
    pub fn update(
        &mut self,
        view: &VehicleView,
        params: &Params,
        dt_s: f64,
    ) -> (TrajectorySetpoint, bool) {
        self.detect_land(view);
        self.auto_disarm(view.t_s, params);
        if self.armed
            && self.mode == FlightMode::Offboard
            && !self.offboard_signal_fresh(view.t_s, params)
        {
            self.offboard_lost(view, params);
        }
        (self.navigate(view, params, dt_s), self.armed)
    }

    fn detect_land(&mut self, view: &VehicleView) {
        if view.contact == Contact::Airborne {
            self.contact_since_s = None;
            self.landed = false;
        } else {
            // Landed is kept while touching (PX4 boots landed); it is declared again only after
            // LAND_DETECT_S of contact, so a touch-and-go is no landing.
            let since = *self.contact_since_s.get_or_insert(view.t_s);
            self.landed |= view.t_s - since >= LAND_DETECT_S;
        }
        if self.armed && !self.landed {
            self.took_off_since_arming = true;
        }
    }

    fn auto_disarm(&mut self, t_s: f64, params: &Params) {
        if !self.armed || !self.landed {
            return;
        }
        let land_s = params.get(Param::ComDisarmLand);
        let preflight_s = params.get(Param::ComDisarmPrflt);
        let landed_since_s = self.contact_since_s.unwrap_or(t_s) + LAND_DETECT_S;
        if self.took_off_since_arming && land_s >= 0.0 && t_s - landed_since_s >= land_s {
            self.notices.push((
                MavSeverity::MAV_SEVERITY_INFO,
                "Disarmed: landed".to_string(),
            ));
            self.disarm();
        } else if !self.took_off_since_arming
            && preflight_s >= 0.0
            && t_s - self.armed_at_s >= preflight_s + SPOOLUP_S
        {
            self.notices.push((
                MavSeverity::MAV_SEVERITY_INFO,
                "Disarmed: no takeoff after arming".to_string(),
            ));
            self.disarm();
        }
    }

    /// COM_OBL_RC_ACT, falling back to NAV_RCL_ACT for the actions that need manual control.
    fn offboard_lost(&mut self, view: &VehicleView, params: &Params) {
        self.failsafe = true;
        let action = match params.get(Param::ComOblRcAct) as i32 {
            0..=2 => match params.get(Param::NavRclAct) as i32 {
                2 => 3,
                3 => 4,
                5 => 6,
                6 => 7,
                _ => 5,
            },
            other => other,
        };
        let name = match action {
            3 => "Return",
            4 => "Land",
            6 => "Terminate",
            7 => "Disarm",
            _ => "Hold",
        };
        self.critical(&format!(
            "Failsafe: offboard signal lost, activating {name}"
        ));
        match action {
            3 => self.enter_mode(FlightMode::Rtl, view, params),
            4 => self.enter_mode(FlightMode::Land, view, params),
            6 | 7 => {
                self.disarm();
                self.failsafe = true;
                self.enter_mode(FlightMode::Hold, view, params);
            }
            _ => self.enter_mode(FlightMode::Hold, view, params),
        }
    }

    fn navigate(&mut self, view: &VehicleView, params: &Params, dt_s: f64) -> TrajectorySetpoint {
        let position = view.estimate.position_ned_m;
        let altitude_m = -position.z;
        let idle = TrajectorySetpoint {
            acceleration_ned_m_s2: Vector3::new(0.0, 0.0, GRAVITY_M_S2),
            yaw_rad: self.hold_yaw_rad,
            ..TrajectorySetpoint::UNUSED
        };
        let hold = |p: Vector3<f64>, yaw_rad| TrajectorySetpoint {
            position_ned_m: p,
            yaw_rad,
            ..TrajectorySetpoint::UNUSED
        };
        let descend = |xy: Vector3<f64>, alt_m: f64, yaw_rad| TrajectorySetpoint {
            position_ned_m: Vector3::new(xy.x, xy.y, f64::NAN),
            velocity_ned_m_s: Vector3::new(
                f64::NAN,
                f64::NAN,
                if alt_m > LAND_ALT1_M {
                    params.get(Param::MpcZVelMaxDn)
                } else {
                    params.get(Param::MpcLandSpeed)
                },
            ),
            yaw_rad,
            ..TrajectorySetpoint::UNUSED
        };
        match self.mode {
            FlightMode::Offboard => match self.offboard_setpoint {
                Some(sp) => sp,
                None => hold(self.hold_position_ned_m, self.hold_yaw_rad),
            },
            _ if self.landed && self.mode != FlightMode::Takeoff => idle,
            FlightMode::Hold | FlightMode::Posctl => {
                hold(self.hold_position_ned_m, self.hold_yaw_rad)
            }
            FlightMode::Takeoff if !self.armed => idle,
            FlightMode::Takeoff => {
                let step_m = params.get(Param::MpcTkoSpeed) * dt_s;
                self.takeoff_ramp_alt_m =
                    (self.takeoff_ramp_alt_m + step_m).min(self.takeoff_alt_m);
                if (altitude_m - self.takeoff_alt_m).abs() < TAKEOFF_ALT_ACCEPT_M {
                    let target = Vector3::new(
                        self.hold_position_ned_m.x,
                        self.hold_position_ned_m.y,
                        -self.takeoff_alt_m,
                    );
                    self.enter_mode(FlightMode::Hold, view, params);
                    self.hold_position_ned_m = target;
                    return hold(target, self.hold_yaw_rad);
                }
                let p = self.hold_position_ned_m;
                hold(
                    Vector3::new(p.x, p.y, -self.takeoff_ramp_alt_m),
                    self.hold_yaw_rad,
                )
            }
            FlightMode::Land => descend(self.hold_position_ned_m, altitude_m, self.hold_yaw_rad),
            FlightMode::Rtl => self.navigate_rtl(position, params, dt_s, descend),
        }
    }

    /// Return: climb to RTL_RETURN_ALT, fly home at cruise speed under MPC_ACC_HOR, land.
    fn navigate_rtl(
        &mut self,
        position: Vector3<f64>,
        params: &Params,
        dt_s: f64,
        descend: impl Fn(Vector3<f64>, f64, f64) -> TrajectorySetpoint,
    ) -> TrajectorySetpoint {
        let altitude_m = -position.z;
        // Never lower than where Return started.
        let return_alt_m = params
            .get(Param::RtlReturnAlt)
            .max(-self.hold_position_ned_m.z);
        let yaw_rad = self.hold_yaw_rad;
        match self.rtl_phase {
            RtlPhase::Climb => {
                if altitude_m >= return_alt_m - TAKEOFF_ALT_ACCEPT_M {
                    self.rtl_phase = RtlPhase::Return { speed_m_s: 0.0 };
                }
                let p = self.hold_position_ned_m;
                TrajectorySetpoint {
                    position_ned_m: Vector3::new(p.x, p.y, -return_alt_m),
                    yaw_rad,
                    ..TrajectorySetpoint::UNUSED
                }
            }
            RtlPhase::Return { speed_m_s } => {
                let to_home = -Vector3::new(position.x, position.y, 0.0);
                let distance_m = to_home.norm();
                if distance_m < NAV_ACC_RAD_M {
                    self.rtl_phase = RtlPhase::Descend;
                    self.hold_position_ned_m = Vector3::zeros();
                    return descend(Vector3::zeros(), altitude_m, yaw_rad);
                }
                let acc_m_s2 = params.get(Param::MpcAccHor);
                let braking_m_s = (2.0 * acc_m_s2 * distance_m).sqrt();
                let speed_m_s = (speed_m_s + acc_m_s2 * dt_s)
                    .min(XY_CRUISE_M_S)
                    .min(braking_m_s);
                self.rtl_phase = RtlPhase::Return { speed_m_s };
                let v = to_home / distance_m * speed_m_s;
                TrajectorySetpoint {
                    position_ned_m: Vector3::new(f64::NAN, f64::NAN, -return_alt_m),
                    velocity_ned_m_s: Vector3::new(v.x, v.y, f64::NAN),
                    yaw_rad,
                    ..TrajectorySetpoint::UNUSED
                }
            }
            RtlPhase::Descend => descend(Vector3::zeros(), altitude_m, yaw_rad),
        }
    }
}

/// PX4's reading of SET_POSITION_TARGET_LOCAL_NED (mavlink_receiver): in LOCAL_NED each field is
/// used unless its ignore bit is set; in BODY_NED the velocity is rotated by the current yaw
/// (vz passes through), any ignored velocity axis ignores all velocity, position is ignored.
// MAV_FRAME_BODY_NED is deprecated in MAVLink (for BODY_FRD) but is what PX4 reads.
#[allow(deprecated)]
pub fn decode_position_target(
    msg: &SET_POSITION_TARGET_LOCAL_NED_DATA,
    estimate: &UavState,
) -> Result<TrajectorySetpoint, String> {
    let mask = msg.type_mask;
    let pick = |ignore: Mask, value: f32| {
        if mask.contains(ignore) {
            f64::NAN
        } else {
            f64::from(value)
        }
    };
    let mut sp = TrajectorySetpoint {
        yaw_rad: pick(Mask::POSITION_TARGET_TYPEMASK_YAW_IGNORE, msg.yaw),
        yaw_rate_rad_s: pick(Mask::POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE, msg.yaw_rate),
        ..TrajectorySetpoint::UNUSED
    };
    if !mask.contains(Mask::POSITION_TARGET_TYPEMASK_FORCE_SET) {
        sp.acceleration_ned_m_s2 = Vector3::new(
            pick(Mask::POSITION_TARGET_TYPEMASK_AX_IGNORE, msg.afx),
            pick(Mask::POSITION_TARGET_TYPEMASK_AY_IGNORE, msg.afy),
            pick(Mask::POSITION_TARGET_TYPEMASK_AZ_IGNORE, msg.afz),
        );
    }
    match msg.coordinate_frame {
        MavFrame::MAV_FRAME_LOCAL_NED => {
            sp.position_ned_m = Vector3::new(
                pick(Mask::POSITION_TARGET_TYPEMASK_X_IGNORE, msg.x),
                pick(Mask::POSITION_TARGET_TYPEMASK_Y_IGNORE, msg.y),
                pick(Mask::POSITION_TARGET_TYPEMASK_Z_IGNORE, msg.z),
            );
            sp.velocity_ned_m_s = Vector3::new(
                pick(Mask::POSITION_TARGET_TYPEMASK_VX_IGNORE, msg.vx),
                pick(Mask::POSITION_TARGET_TYPEMASK_VY_IGNORE, msg.vy),
                pick(Mask::POSITION_TARGET_TYPEMASK_VZ_IGNORE, msg.vz),
            );
        }
        MavFrame::MAV_FRAME_BODY_NED => {
            let any_velocity_ignored = mask.intersects(
                Mask::POSITION_TARGET_TYPEMASK_VX_IGNORE
                    | Mask::POSITION_TARGET_TYPEMASK_VY_IGNORE
                    | Mask::POSITION_TARGET_TYPEMASK_VZ_IGNORE,
            );
            if !any_velocity_ignored {
                let (_, _, yaw_rad) = estimate.attitude.euler_angles();
                let body = Vector3::new(f64::from(msg.vx), f64::from(msg.vy), f64::from(msg.vz));
                sp.velocity_ned_m_s = Rotation3::from_euler_angles(0.0, 0.0, yaw_rad) * body;
            }
        }
        other => return Err(format!("coordinate frame {} unsupported", other as u8)),
    }
    Ok(sp)
}

#[cfg(test)]
#[allow(deprecated)] // BODY_NED and PING: what PX4 speaks
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    fn state_at(position_ned_m: Vector3<f64>, yaw_rad: f64) -> UavState {
        UavState {
            position_ned_m,
            velocity_ned_m_s: Vector3::zeros(),
            attitude: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw_rad),
            angular_velocity_frd_rad_s: Vector3::zeros(),
            acceleration_ned_m_s2: Vector3::zeros(),
            thrust_normalized: 0.0,
        }
    }

    fn view(t_s: f64, state: &UavState, contact: Contact) -> VehicleView<'_> {
        VehicleView {
            t_s,
            estimate: state,
            contact,
        }
    }

    fn velocity_target(vx: f32, frame: MavFrame, mask: u16) -> SET_POSITION_TARGET_LOCAL_NED_DATA {
        SET_POSITION_TARGET_LOCAL_NED_DATA {
            vx,
            type_mask: Mask::from_bits_truncate(mask),
            coordinate_frame: frame,
            target_system: 1,
            target_component: 1,
            ..SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT
        }
    }

    #[test]
    fn heartbeat_mode_encoding_matches_px4() {
        assert_eq!(FlightMode::Offboard.custom_mode().to_u32(), 393_216);
        assert_eq!(FlightMode::Takeoff.custom_mode().to_u32(), 0x0204_0000);
        assert_eq!(FlightMode::Hold.custom_mode().to_u32(), 0x0304_0000);
        assert_eq!(FlightMode::Rtl.custom_mode().to_u32(), 0x0504_0000);
        assert_eq!(FlightMode::Land.custom_mode().to_u32(), 0x0604_0000);
        assert_eq!(FlightMode::Hold.base_mode(), 29);
        assert_eq!(FlightMode::Hold.base_mode() | 128, 157);
        assert_eq!(FlightMode::Offboard.base_mode(), 17);
        assert_eq!(FlightMode::Posctl.base_mode() | 128, 209);
        for mode in [
            FlightMode::Hold,
            FlightMode::Takeoff,
            FlightMode::Land,
            FlightMode::Rtl,
            FlightMode::Offboard,
            FlightMode::Posctl,
        ] {
            let c = mode.custom_mode().to_u32();
            assert_eq!(FlightMode::from_px4(CustomMode::from_u32(c)), Some(mode));
        }
    }

    #[test]
    fn arming_is_denied_in_land_and_return_and_in_offboard_without_signal() {
        let params = Params::default();
        let s = state_at(Vector3::zeros(), 0.0);
        let v = view(1.0, &s, Contact::Ground);
        for mode in [FlightMode::Land, FlightMode::Rtl, FlightMode::Offboard] {
            let mut ap = Autopilot::new(1.0);
            assert_eq!(
                ap.set_mode(mode, &v, &params),
                MavResult::MAV_RESULT_ACCEPTED,
                "disarmed mode change"
            );
            assert_eq!(
                ap.arm_disarm(true, false, &v, &params),
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED,
                "{mode:?}"
            );
            assert!(ap
                .take_notices()
                .iter()
                .any(|(_, n)| n.starts_with("Arming denied")));
            assert!(!ap.armed());
        }
        let mut ap = Autopilot::new(1.0);
        assert_eq!(
            ap.arm_disarm(true, false, &v, &params),
            MavResult::MAV_RESULT_ACCEPTED
        );
    }

    #[test]
    fn offboard_needs_a_fresh_stream_when_armed_and_loss_triggers_return() {
        let params = Params::default();
        let s = state_at(Vector3::new(0.0, 0.0, -5.0), 0.0);
        let mut ap = Autopilot::new(1.0);
        let v0 = view(0.0, &s, Contact::Airborne);
        ap.arm_disarm(true, false, &v0, &params);
        assert_eq!(
            ap.set_mode(FlightMode::Offboard, &v0, &params),
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        );
        ap.on_position_target(
            &velocity_target(1.0, MavFrame::MAV_FRAME_LOCAL_NED, 3527),
            &v0,
        )
        .unwrap();
        assert_eq!(
            ap.set_mode(FlightMode::Offboard, &v0, &params),
            MavResult::MAV_RESULT_ACCEPTED
        );
        let (sp, armed) = ap.update(&view(0.5, &s, Contact::Airborne), &params, 0.004);
        assert!(armed);
        assert_eq!(sp.velocity_ned_m_s.x, 1.0);
        assert_eq!(ap.mode(), FlightMode::Offboard);
        ap.update(&view(1.01, &s, Contact::Airborne), &params, 0.004);
        assert_eq!(ap.mode(), FlightMode::Rtl, "NAV_RCL_ACT 2 = Return");
        assert!(ap.failsafe());
    }

    #[test]
    fn offboard_loss_timeout_scales_with_the_speed_factor() {
        let params = Params::default();
        let s = state_at(Vector3::new(0.0, 0.0, -5.0), 0.0);
        let mut ap = Autopilot::new(4.0);
        let v0 = view(0.0, &s, Contact::Airborne);
        ap.on_position_target(
            &velocity_target(1.0, MavFrame::MAV_FRAME_LOCAL_NED, 3527),
            &v0,
        )
        .unwrap();
        ap.arm_disarm(true, false, &v0, &params);
        ap.set_mode(FlightMode::Offboard, &v0, &params);
        ap.update(&view(3.9, &s, Contact::Airborne), &params, 0.004);
        assert_eq!(ap.mode(), FlightMode::Offboard);
        ap.update(&view(4.1, &s, Contact::Airborne), &params, 0.004);
        assert_eq!(ap.mode(), FlightMode::Rtl);
    }

    #[test]
    fn loss_action_follows_com_obl_rc_act() {
        for (act, expected) in [
            (4.0, FlightMode::Land),
            (5.0, FlightMode::Hold),
            (3.0, FlightMode::Rtl),
        ] {
            let mut params = Params::default();
            params.set("COM_OBL_RC_ACT", act).unwrap();
            let s = state_at(Vector3::new(0.0, 0.0, -5.0), 0.0);
            let mut ap = Autopilot::new(1.0);
            let v0 = view(0.0, &s, Contact::Airborne);
            ap.on_position_target(
                &velocity_target(0.0, MavFrame::MAV_FRAME_LOCAL_NED, 3527),
                &v0,
            )
            .unwrap();
            ap.arm_disarm(true, false, &v0, &params);
            ap.set_mode(FlightMode::Offboard, &v0, &params);
            ap.update(&view(2.0, &s, Contact::Airborne), &params, 0.004);
            assert_eq!(ap.mode(), expected, "COM_OBL_RC_ACT {act}");
        }
    }

    #[test]
    fn body_frame_velocity_is_rotated_by_yaw_and_other_frames_are_refused() {
        let s = state_at(Vector3::zeros(), std::f64::consts::FRAC_PI_2);
        let sp = decode_position_target(
            &velocity_target(1.0, MavFrame::MAV_FRAME_BODY_NED, 1479),
            &s,
        )
        .unwrap();
        assert!(
            (sp.velocity_ned_m_s - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-9,
            "{sp:?}"
        );
        assert!(sp.position_ned_m.x.is_nan() && sp.yaw_rad.is_nan() && sp.yaw_rate_rad_s == 0.0);
        let ignored_vz = decode_position_target(
            &velocity_target(1.0, MavFrame::MAV_FRAME_BODY_NED, 1479 | 32),
            &s,
        )
        .unwrap();
        assert!(ignored_vz.velocity_ned_m_s.x.is_nan());
        let err = decode_position_target(
            &velocity_target(1.0, MavFrame::MAV_FRAME_LOCAL_OFFSET_NED, 3527),
            &s,
        )
        .unwrap_err();
        assert_eq!(err, "coordinate frame 7 unsupported");
    }

    #[test]
    fn local_frame_masks_select_fields() {
        let s = state_at(Vector3::zeros(), 0.0);
        let mut msg = velocity_target(1.0, MavFrame::MAV_FRAME_LOCAL_NED, 2552);
        msg.x = 3.0;
        msg.yaw = 0.5;
        let sp = decode_position_target(&msg, &s).unwrap();
        assert_eq!(sp.position_ned_m.x, 3.0);
        assert!(sp.velocity_ned_m_s.x.is_nan(), "2552 ignores velocity");
        assert_eq!(sp.yaw_rad, 0.5);
        assert!(sp.yaw_rate_rad_s.is_nan());
    }

    #[test]
    fn disarm_in_air_needs_force_and_auto_disarm_after_landing() {
        let params = Params::default();
        let air = state_at(Vector3::new(0.0, 0.0, -3.0), 0.0);
        let mut ap = Autopilot::new(1.0);
        ap.arm_disarm(true, false, &view(0.0, &air, Contact::Ground), &params);
        ap.update(&view(1.0, &air, Contact::Airborne), &params, 0.004);
        assert_eq!(
            ap.arm_disarm(false, false, &view(1.0, &air, Contact::Airborne), &params),
            MavResult::MAV_RESULT_TEMPORARILY_REJECTED
        );
        let ground = state_at(Vector3::zeros(), 0.0);
        ap.update(&view(10.0, &ground, Contact::Ground), &params, 0.004);
        assert!(
            !ap.landed(),
            "land detector needs {LAND_DETECT_S} s of contact"
        );
        ap.update(&view(10.6, &ground, Contact::Ground), &params, 0.004);
        assert_eq!(ap.landed_state(), LandedState::OnGround);
        assert!(ap.armed());
        ap.update(&view(12.4, &ground, Contact::Ground), &params, 0.004);
        assert!(ap.armed(), "COM_DISARM_LAND is 2 s after landing");
        ap.update(&view(12.6, &ground, Contact::Ground), &params, 0.004);
        assert!(!ap.armed());
    }

    #[test]
    fn arming_right_after_boot_is_not_a_takeoff() {
        let params = Params::default();
        let ground = state_at(Vector3::zeros(), 0.0);
        let mut ap = Autopilot::new(1.0);
        ap.update(&view(0.004, &ground, Contact::Ground), &params, 0.004);
        ap.arm_disarm(true, false, &view(0.008, &ground, Contact::Ground), &params);
        for step in 3..1000 {
            ap.update(
                &view(step as f64 * 0.004, &ground, Contact::Ground),
                &params,
                0.004,
            );
        }
        assert!(ap.landed());
        assert!(
            ap.armed(),
            "an armed vehicle that never left the ground is not 'landed after takeoff'"
        );
    }

    #[test]
    fn auto_disarm_without_takeoff_after_com_disarm_prflt() {
        let params = Params::default();
        let ground = state_at(Vector3::zeros(), 0.0);
        let mut ap = Autopilot::new(1.0);
        ap.arm_disarm(true, false, &view(0.0, &ground, Contact::Ground), &params);
        ap.update(&view(10.9, &ground, Contact::Ground), &params, 0.004);
        assert!(ap.armed());
        ap.update(&view(11.1, &ground, Contact::Ground), &params, 0.004);
        assert!(!ap.armed());
    }

    #[test]
    fn takeoff_target_is_amsl_and_nan_means_mis_takeoff_alt() {
        let params = Params::default();
        let ground = state_at(Vector3::zeros(), 0.0);
        let v = view(0.0, &ground, Contact::Ground);
        let mut ap = Autopilot::new(1.0);
        ap.takeoff(f64::NAN, 488.0, &v, &params);
        assert_eq!(ap.mode(), FlightMode::Takeoff);
        assert_eq!(ap.takeoff_alt_m, 2.5);
        ap.takeoff(488.0 + 3.5, 488.0, &v, &params);
        assert_eq!(ap.takeoff_alt_m, 3.5);
        let high = state_at(Vector3::new(0.0, 0.0, -10.0), 0.0);
        ap.takeoff(
            488.0 + 3.5,
            488.0,
            &view(0.0, &high, Contact::Airborne),
            &params,
        );
        assert_eq!(
            ap.takeoff_alt_m, 10.0,
            "a target below the current altitude gives no climb"
        );
    }
}
