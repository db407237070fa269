//! The offboard part (MAVSDK's `plugins/offboard/` in small): keeps streaming the current
//! velocity setpoint to the autopilot and refuses to start without one
//! ([`OffboardError::NoSetpointSet`]). It owns no socket: it sends through the [`Link`]; the
//! flight asks for OFFBOARD once the stream is live.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use mavlink::dialects::common::{
    MavFrame, PositionTargetTypemask, SET_POSITION_TARGET_LOCAL_NED_DATA,
};
use thiserror::Error;

use crate::link::{Link, LinkError};
use crate::worker::Worker;

/// type_mask for a velocity-only setpoint in MAV_FRAME_LOCAL_NED: position, acceleration, yaw and
/// yaw rate ignored (3527, px4-interop.md section 4).
pub const VELOCITY_ONLY_TYPE_MASK: u16 = 3527;
/// The setpoint is resent at least this often (MAVSDK: 20 Hz; PX4 wants > 2 Hz).
pub const RESEND_PERIOD: Duration = Duration::from_millis(50);

#[derive(Debug, Error)]
pub enum OffboardError {
    #[error("offboard cannot start without a setpoint")]
    NoSetpointSet,
    #[error(transparent)]
    Link(#[from] LinkError),
}

/// The SET_POSITION_TARGET_LOCAL_NED of a velocity in NED (m/s, z down); the target ids are
/// filled in by the link.
pub fn velocity_setpoint(
    time_boot_ms: u32,
    velocity_ned_m_s: [f32; 3],
) -> SET_POSITION_TARGET_LOCAL_NED_DATA {
    SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
        type_mask: PositionTargetTypemask::from_bits_truncate(VELOCITY_ONLY_TYPE_MASK),
        vx: velocity_ned_m_s[0],
        vy: velocity_ned_m_s[1],
        vz: velocity_ned_m_s[2],
        ..SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT
    }
}

struct Shared {
    link: Arc<Link>,
    setpoint: Mutex<Option<([f32; 3], Instant)>>,
    streaming: AtomicBool,
}

impl Shared {
    /// Sends the current setpoint and notes when.
    fn send_current(&self) -> Result<(), LinkError> {
        let mut setpoint = self.setpoint.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((velocity, sent_at)) = setpoint.as_mut() {
            self.link
                .send_setpoint(velocity_setpoint(self.link.boot_ms(), *velocity))?;
            *sent_at = Instant::now();
        }
        Ok(())
    }

    fn stream_loop(&self, stop: &AtomicBool) {
        while !stop.load(Ordering::Relaxed) {
            if self.streaming.load(Ordering::Relaxed) {
                let due = self
                    .setpoint
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .is_some_and(|(_, sent_at)| sent_at.elapsed() >= RESEND_PERIOD);
                if due {
                    if let Err(e) = self.send_current() {
                        tracing::warn!(error = %e, "setpoint not sent");
                    }
                }
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }
}

/// Streams the current velocity setpoint while started.
pub struct Offboard {
    shared: Arc<Shared>,
    _stream: Option<Worker>,
}

impl Offboard {
    pub fn new(link: Arc<Link>) -> Self {
        let shared = Arc::new(Shared {
            link,
            setpoint: Mutex::new(None),
            streaming: AtomicBool::new(false),
        });
        let s = Arc::clone(&shared);
        let stream = Worker::spawn("offboard", move |stop| s.stream_loop(stop)).ok();
        Self {
            shared,
            _stream: stream,
        }
    }

    /// Sets the velocity to fly (NED, m/s); while streaming it goes out at once (the latency
    /// from frame to setpoint is not the resend period's) and is resent until replaced.
    pub fn set_velocity_ned(&self, velocity_ned_m_s: [f32; 3]) -> Result<(), LinkError> {
        *self
            .shared
            .setpoint
            .lock()
            .unwrap_or_else(|e| e.into_inner()) = Some((velocity_ned_m_s, Instant::now()));
        if self.is_streaming() {
            self.shared.send_current()?;
        }
        Ok(())
    }

    pub fn is_streaming(&self) -> bool {
        self.shared.streaming.load(Ordering::Relaxed)
    }

    /// Starts streaming the setpoint set last.
    pub fn start_streaming(&self) -> Result<(), OffboardError> {
        if self
            .shared
            .setpoint
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .is_none()
        {
            return Err(OffboardError::NoSetpointSet);
        }
        self.shared.send_current()?;
        self.shared.streaming.store(true, Ordering::Relaxed);
        Ok(())
    }

    /// Stops sending setpoints (the mode is left to the autopilot / the caller).
    pub fn stop_streaming(&self) {
        if self.shared.streaming.swap(false, Ordering::Relaxed) {
            tracing::info!("setpoint stream stopped");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::address::MavlinkAddress;
    use crate::link::LinkConfig;

    #[test]
    fn the_setpoint_is_velocity_only_in_local_ned() {
        let s = velocity_setpoint(1234, [1.0, -2.0, 0.5]);
        assert_eq!(s.coordinate_frame, MavFrame::MAV_FRAME_LOCAL_NED);
        assert_eq!(s.type_mask.bits(), 3527);
        assert_eq!((s.vx, s.vy, s.vz, s.time_boot_ms), (1.0, -2.0, 0.5, 1234));
        // Ignored: x y z (1 2 4), accelerations (64 128 256), yaw (1024), yaw rate (2048).
        assert_eq!(3527, 1 | 2 | 4 | 64 | 128 | 256 | 1024 | 2048);
    }

    #[test]
    fn start_without_a_setpoint_is_refused() {
        let address = MavlinkAddress::parse("udpin:127.0.0.1:0").unwrap();
        let link = Link::open(&address, LinkConfig::default(), None, false, None).unwrap();
        let offboard = Offboard::new(Arc::clone(&link));
        assert!(matches!(
            offboard.start_streaming(),
            Err(OffboardError::NoSetpointSet)
        ));
        assert!(!offboard.is_streaming());
        drop(offboard);
        link.close();
    }
}
