//! Message dispatch: what the stand-in does with each message a link delivers (commands and
//! their acks, modes, setpoints, parameters, time sync, ping), as PX4's MAVLink module does.

use mavlink::dialects::common::*;

use super::*;

impl Server {
    // PX4 still answers SET_MODE and PING, which MAVLink marks deprecated.
    #[allow(deprecated)]
    pub(super) fn handle(&mut self, link: LinkId, rx: Received, now_us: u64) -> anyhow::Result<()> {
        let message = &rx.message;
        let for_other_system = message
            .target_system_id()
            .is_some_and(|s| s != 0 && s != SYSTEM_ID);
        let for_other_component = message
            .target_component_id()
            .is_some_and(|c| c != 0 && c != AUTOPILOT_COMPONENT_ID);
        if for_other_system || for_other_component {
            return Ok(());
        }
        let asker = (rx.header.system_id as u8, rx.header.component_id);
        match message {
            MavMessage::COMMAND_LONG(c) => {
                let p = [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ];
                self.command(link, asker, c.command, p, now_us)
            }
            MavMessage::COMMAND_INT(c) => {
                let p = [
                    c.param1, c.param2, c.param3, c.param4, c.x as f32, c.y as f32, c.z,
                ];
                self.command(link, asker, c.command, p, now_us)
            }
            MavMessage::SET_MODE(m) => {
                let mode = CustomMode::from_u32(m.custom_mode);
                let result = self.set_mode(m.base_mode.bits(), mode);
                self.ack(link, asker, MavCmd::MAV_CMD_DO_SET_MODE, result, now_us)
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(target) => {
                let e = &mut self.episode;
                let view = VehicleView::of(&e.world);
                match e.autopilot.on_position_target(target, &view) {
                    Ok(()) => Ok(()),
                    Err(text) => {
                        self.broadcast_text(MavSeverity::MAV_SEVERITY_CRITICAL, &text, now_us)
                    }
                }
            }
            MavMessage::TIMESYNC(t) if t.tc1 == 0 => {
                let reply = MavMessage::TIMESYNC(TIMESYNC_DATA {
                    tc1: (self.boot_s * 1e9) as i64,
                    ts1: t.ts1,
                    target_system: asker.0,
                    target_component: asker.1,
                });
                self.send_vehicle(link, &reply, now_us)
            }
            MavMessage::PING(p) if p.target_system == 0 && p.target_component == 0 => {
                let reply = MavMessage::PING(PING_DATA {
                    time_usec: p.time_usec,
                    seq: p.seq,
                    target_system: asker.0,
                    target_component: asker.1,
                });
                self.send_vehicle(link, &reply, now_us)
            }
            MavMessage::PARAM_REQUEST_LIST(_) => {
                let replies = self.params.list();
                self.param_replies(link, replies, now_us)
            }
            MavMessage::PARAM_REQUEST_READ(r) => {
                let reply = self.params.read(r, asker);
                self.param_replies(link, vec![reply], now_us)
            }
            MavMessage::PARAM_SET(s) => {
                let replies = self.params.handle_set(s, asker);
                self.param_replies(link, replies, now_us)
            }
            _ => Ok(()),
        }
    }

    fn param_replies(
        &mut self,
        link: LinkId,
        replies: Vec<crate::params::ParamReply>,
        now_us: u64,
    ) -> anyhow::Result<()> {
        use crate::params::ParamReply;
        for reply in replies {
            match reply {
                ParamReply::ToAsker(m) => self.send_vehicle(link, &m, now_us)?,
                ParamReply::ToAll(m) => {
                    for l in LinkId::ALL {
                        self.send_vehicle(l, &m, now_us)?;
                    }
                }
                ParamReply::StatusText(text) => {
                    self.broadcast_text(MavSeverity::MAV_SEVERITY_WARNING, &text, now_us)?
                }
            }
        }
        Ok(())
    }

    fn ack(
        &mut self,
        link: LinkId,
        asker: (u8, u8),
        command: MavCmd,
        result: MavResult,
        now_us: u64,
    ) -> anyhow::Result<()> {
        let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
            command,
            result,
            target_system: asker.0,
            target_component: asker.1,
            ..COMMAND_ACK_DATA::DEFAULT
        });
        self.send_vehicle(link, &ack, now_us)?;
        self.send_notices(now_us)
    }

    /// DO_SET_MODE / SET_MODE: only PX4 custom modes (base_mode bit CUSTOM_MODE_ENABLED).
    fn set_mode(&mut self, base_mode: u8, mode: CustomMode) -> MavResult {
        let e = &mut self.episode;
        let view = VehicleView::of(&e.world);
        if base_mode & 1 == 0 {
            return MavResult::MAV_RESULT_DENIED;
        }
        match FlightMode::from_px4(mode) {
            Some(mode) => e.autopilot.set_mode(mode, &view, &self.params),
            None => MavResult::MAV_RESULT_DENIED,
        }
    }

    // MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: the legacy 520 PX4 still serves.
    #[allow(deprecated)]
    fn command(
        &mut self,
        link: LinkId,
        asker: (u8, u8),
        command: MavCmd,
        p: [f32; 7],
        now_us: u64,
    ) -> anyhow::Result<()> {
        let e = &mut self.episode;
        let view = VehicleView::of(&e.world);
        let result = match command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM if p[0] == 0.0 || p[0] == 1.0 => {
                let arm = p[0] == 1.0;
                e.autopilot
                    .arm_disarm(arm, p[1] == FORCE_ARM_DISARM_MAGIC, &view, &self.params)
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => MavResult::MAV_RESULT_DENIED,
            MavCmd::MAV_CMD_DO_SET_MODE => {
                let mode = CustomMode {
                    main: p[1] as u8,
                    sub: p[2] as u8,
                };
                self.set_mode(p[0] as u8, mode)
            }
            MavCmd::MAV_CMD_NAV_TAKEOFF => e.autopilot.takeoff(
                f64::from(p[6]),
                self.cfg.home.altitude_amsl_m,
                &view,
                &self.params,
            ),
            MavCmd::MAV_CMD_NAV_LAND => e.autopilot.set_mode(FlightMode::Land, &view, &self.params),
            MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH => {
                e.autopilot.set_mode(FlightMode::Rtl, &view, &self.params)
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                self.schedules[link as usize].set_interval(p[0] as u32, p[1], self.boot_s)
            }
            MavCmd::MAV_CMD_REQUEST_MESSAGE | MavCmd::MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
                let id = if command == MavCmd::MAV_CMD_REQUEST_MESSAGE {
                    p[0] as u32
                } else {
                    telemetry::id::AUTOPILOT_VERSION
                };
                match telemetry::vehicle_message(id, &self.snapshot(now_us)) {
                    Some(m) => {
                        self.send_vehicle(link, &m, now_us)?;
                        MavResult::MAV_RESULT_ACCEPTED
                    }
                    None => MavResult::MAV_RESULT_DENIED,
                }
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        };
        self.ack(link, asker, command, result, now_us)
    }
}
