//! One control period from a camera frame to a velocity setpoint: the LVS, the observation of
//! the policy's layout, the policy, and the action's scaling into a NED velocity — what training
//! does in process, so the policy sees in flight what it saw in training. Then, once the
//! setpoint is sent, the LVS's acquisition if the frame found nothing ([`ControlStep::acquire`]).
//! With a calibrated lens ([`ControlStep::with_lens`]) each frame is first rectified to the
//! pinhole of the policy's contract, the camera the LVS saw in training.

use image::GrayImage;
use lvs::layout::Observer;
use lvs::lens::{Calibration, CalibrationError, Rectifier};
use lvs::track::VehicleState;
use lvs::{Detection, LandingVisionSystem, LvsOutput};

use policy::{Contract, Feedforward, Policy, PolicyError};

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
    /// What the policy's horizontal velocities are added to.
    feedforward: Feedforward,
    policy: Policy,
    observation: Vec<f32>,
    /// The lens's rectifier and the last frame rectified (None: a pinhole camera).
    lens: Option<(Rectifier, GrayImage)>,
}

impl ControlStep {
    pub fn new(lvs: LandingVisionSystem, policy: Policy) -> Self {
        let c = policy.contract();
        Self {
            lvs,
            observer: Observer::new(c.layout, c.pinhole(), 1.0 / c.control_rate_hz),
            feedforward: Feedforward::new(&c.action_map(), c.pinhole(), 1.0 / c.control_rate_hz),
            observation: Vec::with_capacity(c.layout.n_values()),
            policy,
            lens: None,
        }
    }

    /// The step for a camera with the lens of `calibration`: refused if its frames are not of
    /// the contract's size or do not cover the contract's pinhole.
    pub fn with_lens(self, calibration: &Calibration) -> Result<Self, CalibrationError> {
        let target = self.policy.contract().pinhole();
        let calibrated = (calibration.width_px, calibration.height_px);
        if calibrated != (target.width_px, target.height_px) {
            return Err(CalibrationError::Mismatch(format!(
                "its {}x{} frames are not the {}x{} the policy was trained on",
                calibrated.0, calibrated.1, target.width_px, target.height_px
            )));
        }
        let rectifier = Rectifier::new(calibration, target)?;
        let frame = GrayImage::new(target.width_px, target.height_px);
        Ok(Self {
            lens: Some((rectifier, frame)),
            ..self
        })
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
        self.feedforward.reset();
    }

    /// The observation of the last step.
    pub fn observation(&self) -> &[f32] {
        &self.observation
    }

    /// Runs the period on `frame` with what PX4 says of the vehicle now.
    pub fn step(&mut self, frame: &GrayImage, vehicle: &VehicleState) -> Step {
        let frame = match &mut self.lens {
            Some((rectifier, rectified)) => {
                rectifier.rectify(frame, rectified);
                &*rectified
            }
            None => frame,
        };
        let lvs = self.lvs.process(frame);
        self.observer.observe(&lvs, vehicle, &mut self.observation);
        self.feedforward.update(&lvs, vehicle);
        let action = self.policy.act(&self.observation);
        let base_ne_m_s = self.feedforward.velocity_ne_m_s();
        let velocity_ned_m_s = action
            .as_ref()
            .ok()
            .map(|a| self.policy.contract().velocity_ned_m_s(*a, base_ne_m_s));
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
        match &self.lens {
            Some((_, rectified)) => self.lvs.acquire(rectified),
            None => self.lvs.acquire(frame),
        }
    }
}
