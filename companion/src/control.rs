//! One control period from a camera frame to a velocity setpoint: the LVS, the observation of
//! the policy's layout, the policy, and the action's scaling into a NED velocity — what training
//! does in process, so the policy sees in flight what it saw in training. Then, once the
//! setpoint is sent, the LVS's acquisition if the frame found nothing ([`ControlStep::acquire`]).

use image::GrayImage;
use lvs::layout::Observer;
use lvs::track::{Pinhole, VehicleState};
use lvs::{Detection, LandingVisionSystem, LvsOutput};

use policy::{Contract, Policy, PolicyError};

/// What one period produced.
#[derive(Debug)]
pub struct Step {
    pub lvs: LvsOutput,
    /// The policy's raw action (tanh range), or why it failed.
    pub action: Result<[f32; 3], PolicyError>,
    /// The action scaled by the contract into a velocity, NED, m/s (before PX4's limits).
    pub velocity_ned_m_s: Option<[f32; 3]>,
}

/// The LVS and the policy with the observation between them.
pub struct ControlStep {
    lvs: LandingVisionSystem,
    observer: Observer,
    policy: Policy,
    observation: Vec<f32>,
}

impl ControlStep {
    pub fn new(lvs: LandingVisionSystem, policy: Policy) -> Self {
        let c = policy.contract();
        let camera = Pinhole {
            width_px: c.camera_width_px,
            height_px: c.camera_height_px,
            fov_deg: c.camera_fov_deg,
        };
        Self {
            lvs,
            observer: Observer::new(c.layout, camera, 1.0 / c.control_rate_hz),
            observation: Vec::with_capacity(c.layout.n_values()),
            policy,
        }
    }

    pub fn contract(&self) -> &Contract {
        self.policy.contract()
    }

    pub fn policy(&self) -> &Policy {
        &self.policy
    }

    /// Forgets the flight so far (the LVS's memory, the marker's track), as at the start of an
    /// episode.
    pub fn reset(&mut self) {
        self.lvs.reset();
        self.observer.reset();
    }

    /// The observation of the last step.
    pub fn observation(&self) -> &[f32] {
        &self.observation
    }

    /// Runs the period on `frame` with what PX4 says of the vehicle now.
    pub fn step(&mut self, frame: &GrayImage, vehicle: &VehicleState) -> Step {
        let lvs = self.lvs.process(frame);
        self.observer.observe(&lvs, vehicle, &mut self.observation);
        let action = self.policy.act(&self.observation);
        let velocity_ned_m_s = action
            .as_ref()
            .ok()
            .map(|a| self.policy.contract().velocity_ned_m_s(*a));
        Step {
            lvs,
            action,
            velocity_ned_m_s,
        }
    }

    /// The full-frame search of the last step's `frame` if it found nothing (else nothing), for
    /// the next step to track: run it after the step's setpoint is sent, before the next frame
    /// (see [`LandingVisionSystem::acquire`]).
    pub fn acquire(&mut self, frame: &GrayImage) -> Option<Detection> {
        self.lvs.acquire(frame)
    }
}
