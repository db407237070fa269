//! The whole Landing Vision System per frame: marker detection (ORB + matching + RANSAC), then
//! highlight/darken, the DSC to 3x3 and ghosting into the 9-value state. What the companion
//! runs in flight and training runs in simulation.
//!
//! Detection tracks: after a frame with a detection, the next frame is searched only around it
//! ([`MarkerDetector::track`], a fraction of the cost). When that fails, or there is no previous
//! detection, or the frame size changed, the frame's output says the marker was not found and
//! the whole frame is searched afterwards ([`LandingVisionSystem::acquire`], an acquisition):
//! what it finds is where the next frame is tracked. The acquisition, 3 to 10 times a tracking
//! step, thus never delays a frame's output: the companion runs it after the frame's setpoint
//! is sent, in the time before the next frame, and training runs it in the same place, so the
//! policy learns the one frame it costs to (re)acquire the marker.

use image::GrayImage;

use crate::detect::{Detection, DetectorParams, MarkerDetector, MarkerTemplate};
use crate::state::{
    attention_image, localise, Ghosting, StateParams, ATTENTION_SIDE_PX, STATE_LEN,
};

/// One frame's result.
#[derive(Debug, Clone, PartialEq)]
pub struct LvsOutput {
    /// The ghosted state the policy sees (row-major 3x3, row 0 = image top = UAV forward).
    pub state: [f32; STATE_LEN],
    /// What the detector found in this frame.
    pub detection: Option<Detection>,
    /// Frames since the marker was last found (0: found in this frame).
    pub frames_since_detection: u32,
}

impl LvsOutput {
    /// A frame in which the marker was found centred at `center_px` (30 inliers of 40 matches,
    /// an empty state): for the tests of what consumes the LVS.
    pub fn found_at(center_px: [f32; 2]) -> Self {
        Self {
            state: [0.0; STATE_LEN],
            detection: Some(Detection {
                corners_px: [[0.0; 2]; 4],
                bbox_px: [0.0; 4],
                center_px,
                matches: 40,
                inliers: 30,
                confidence: 0.8,
            }),
            frames_since_detection: 0,
        }
    }

    /// A frame `frames` after the last one that found the marker, itself finding nothing.
    pub fn lost_for(frames: u32) -> Self {
        Self {
            detection: None,
            frames_since_detection: frames,
            ..Self::found_at([0.0; 2])
        }
    }
}

/// The LVS with its per-flight memory (the previous detection, ghosting history, last state
/// with the UGV).
#[derive(Clone)]
pub struct LandingVisionSystem {
    detector: MarkerDetector,
    params: StateParams,
    ghost: Ghosting,
    attention: Box<[f32; ATTENTION_SIDE_PX * ATTENTION_SIDE_PX]>,
    /// Where the next frame is tracked: the previous frame's detection, or what the acquisition
    /// after it found, with that frame's size.
    previous: Option<(Detection, (u32, u32))>,
    /// Whether the last processed frame found nothing, so that [`LandingVisionSystem::acquire`]
    /// searches it.
    acquisition_due: bool,
}

impl LandingVisionSystem {
    pub fn new(template: MarkerTemplate, detector: DetectorParams, params: StateParams) -> Self {
        Self {
            detector: MarkerDetector::new(template, detector),
            ghost: Ghosting::new(&params),
            params,
            attention: Box::new([0.0; ATTENTION_SIDE_PX * ATTENTION_SIDE_PX]),
            previous: None,
            acquisition_due: false,
        }
    }

    /// Runs the LVS on one frame: tracks the previous frame's detection (or what the
    /// acquisition after it found) if there is one and the frame size is the same. When that
    /// finds nothing, the output has no detection and [`LandingVisionSystem::acquire`] is due
    /// on this frame. Deterministic given the frames (and acquisitions) since the last
    /// [`LandingVisionSystem::reset`]; never panics.
    pub fn process(&mut self, frame: &GrayImage) -> LvsOutput {
        let size = frame.dimensions();
        let detection = match self.previous.take() {
            Some((previous, previous_size)) if previous_size == size => {
                self.detector.track(frame, &previous)
            }
            _ => None,
        };
        self.previous = detection.map(|d| (d, size));
        self.acquisition_due = detection.is_none();
        let grid = detection.as_ref().map(|d| {
            let (w, h) = size;
            attention_image(
                frame.as_raw(),
                w as usize,
                h as usize,
                d.bbox_px,
                &self.params,
                &mut self.attention,
            );
            localise(&self.attention)
        });
        let state = self.ghost.push(grid);
        LvsOutput {
            state,
            detection,
            frames_since_detection: self.ghost.frames_since_seen(),
        }
    }

    /// The pixels the next [`LandingVisionSystem::process`] of a `w` x `h` frame reads:
    /// `[x0, y0, x1, y1)`, the tracking region around the previous detection; None when it
    /// would read none (nothing to track: the frame's output is "not found" and
    /// [`LandingVisionSystem::acquire`], which reads every pixel, follows). With the default
    /// `darken` of 0 the state reads no pixel itself; with a darkened background it reads them
    /// all, and this is the whole frame.
    pub fn region_to_process(&self, w: u32, h: u32) -> Option<[u32; 4]> {
        let (previous, size) = self.previous.as_ref()?;
        if *size != (w, h) {
            return None;
        }
        if self.params.darken > 0.0 {
            return Some([0, 0, w, h]);
        }
        self.detector.tracking_region(w, h, previous)
    }

    /// Whether [`LandingVisionSystem::acquire`] will search the frame last processed.
    pub fn acquisition_due(&self) -> bool {
        self.acquisition_due
    }

    /// Searches the whole of `frame`, the frame last given to [`LandingVisionSystem::process`],
    /// if that found nothing (else does nothing): where it finds the marker is where the next
    /// frame is tracked. Returns the detection it made, `None` when it was not due or found
    /// nothing. Call it once the frame's output has been used and before the next frame.
    pub fn acquire(&mut self, frame: &GrayImage) -> Option<Detection> {
        if !std::mem::take(&mut self.acquisition_due) {
            return None;
        }
        let found = self.detector.detect(frame);
        self.previous = found.map(|d| (d, frame.dimensions()));
        found
    }

    /// Forgets the flight so far (a new episode): the ghosting history and the previous
    /// detection, so the next frame finds nothing and is then acquired.
    pub fn reset(&mut self) {
        self.ghost.reset();
        self.previous = None;
        self.acquisition_due = false;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::testframes::{self, Camera, Pose};
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    fn lvs() -> LandingVisionSystem {
        LandingVisionSystem::new(
            testframes::template().clone(),
            DetectorParams::default(),
            StateParams::default(),
        )
    }

    /// Frames of a synthetic landing over one ground: the marker grows from `first_px` to
    /// `last_px` over `n` frames and is hidden in the frames `hidden`.
    fn landing(
        rng: &mut ChaCha8Rng,
        camera: &Camera,
        n: usize,
        first_px: f64,
        last_px: f64,
        hidden: std::ops::Range<usize>,
    ) -> Vec<(GrayImage, Option<Pose>)> {
        let ground = testframes::background(rng, camera);
        (0..n)
            .map(|i| {
                let pose = (!hidden.contains(&i))
                    .then(|| testframes::landing_pose(camera, i, n, first_px, last_px));
                let texture = pose
                    .as_ref()
                    .map(|p| crate::marker::generate(testframes::texture_side_px(p)));
                let frame =
                    testframes::render(rng, camera, &ground, pose.as_ref().zip(texture.as_ref()));
                (frame, pose)
            })
            .collect()
    }

    /// One frame as the companion and training run it: the output, then the acquisition.
    fn step(lvs: &mut LandingVisionSystem, frame: &GrayImage) -> (LvsOutput, Option<Detection>) {
        let out = lvs.process(frame);
        let acquired = lvs.acquire(frame);
        (out, acquired)
    }

    #[test]
    fn tracks_a_landing_within_3_px_and_reacquires_one_frame_after_the_marker_was_hidden() {
        let camera = Camera::wide(320, 240);
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        let frames = landing(&mut rng, &camera, 36, 45.0, 170.0, 14..17);
        let mut lvs = lvs();
        for (i, (frame, pose)) in frames.iter().enumerate() {
            let (out, acquired) = step(&mut lvs, frame);
            match (i, pose) {
                // No track to follow: the output finds nothing, the acquisition after it does.
                (0 | 17, Some(p)) => {
                    assert_eq!(out.detection, None, "frame {i}");
                    let e = testframes::center_error_px(acquired.as_ref(), p);
                    assert!(e <= 3.0, "frame {i}: acquired {e:.1} px off: {acquired:?}");
                }
                (_, Some(p)) if p.fully_visible(&camera) => {
                    let e = testframes::center_error_px(out.detection.as_ref(), p);
                    assert!(e <= 3.0, "frame {i}: centre off by {e:.1} px: {out:?}");
                    assert_eq!(acquired, None, "frame {i}: tracked, no acquisition");
                }
                (_, Some(_)) => {}
                (_, None) => {
                    assert_eq!((out.detection, acquired), (None, None), "frame {i}: hidden");
                    assert_eq!(out.frames_since_detection, i as u32 - 13);
                }
            }
        }
    }

    #[test]
    fn acquire_runs_once_after_a_frame_that_found_nothing_and_a_skipped_one_leaves_no_track() {
        let camera = Camera::wide(320, 240);
        let mut rng = ChaCha8Rng::seed_from_u64(34);
        let frames = landing(&mut rng, &camera, 2, 80.0, 84.0, 0..0);
        let mut lvs = lvs();
        assert_eq!(lvs.acquire(&frames[0].0), None, "nothing processed yet");
        assert_eq!(lvs.process(&frames[0].0).detection, None);
        assert!(lvs.acquire(&frames[0].0).is_some());
        assert_eq!(lvs.acquire(&frames[0].0), None, "already acquired");
        assert!(lvs.process(&frames[1].0).detection.is_some());
        assert_eq!(lvs.acquire(&frames[1].0), None, "tracked: nothing due");
        lvs.reset();
        assert_eq!(lvs.process(&frames[0].0).detection, None);
        // Its acquisition skipped: the next frame has nothing to track either.
        assert_eq!(lvs.process(&frames[1].0).detection, None);
        assert!(lvs.acquire(&frames[1].0).is_some());
    }

    #[test]
    fn reset_forgets_the_previous_detection_and_results_repeat() {
        let camera = Camera::wide(320, 240);
        let mut rng = ChaCha8Rng::seed_from_u64(32);
        let frames = landing(&mut rng, &camera, 3, 80.0, 84.0, 0..0);
        let mut a = lvs();
        let (first, acquired) = step(&mut a, &frames[0].0);
        assert!(first.detection.is_none() && acquired.is_some());
        let (second, _) = step(&mut a, &frames[1].0);
        assert!(second.detection.is_some(), "{second:?}");
        a.reset();
        let after_reset = step(&mut a, &frames[1].0);
        assert_eq!(after_reset.0.detection, None, "reset forgets the detection");
        assert_eq!(
            after_reset,
            step(&mut lvs(), &frames[1].0),
            "as a fresh LVS"
        );
        // The same frames give the same outputs.
        let mut b = lvs();
        a.reset();
        for (frame, _) in &frames {
            assert_eq!(step(&mut a, frame), step(&mut b, frame));
        }
    }

    #[test]
    fn frame_size_changes_and_empty_frames_never_panic() {
        let small = Camera::wide(320, 240);
        let big = Camera::wide(640, 480);
        let mut rng = ChaCha8Rng::seed_from_u64(33);
        let at_320 = landing(&mut rng, &small, 2, 70.0, 70.0, 0..0);
        let at_640 = landing(&mut rng, &big, 2, 140.0, 140.0, 0..0);
        let mut lvs = lvs();
        assert!(step(&mut lvs, &at_320[0].0).1.is_some());
        // A new frame size: not tracked in the old coordinates, acquired anew.
        let (out, acquired) = step(&mut lvs, &at_640[0].0);
        assert_eq!(out.detection, None);
        let e = testframes::center_error_px(acquired.as_ref(), at_640[0].1.as_ref().unwrap());
        assert!(e <= 3.0, "{acquired:?}");
        assert!(step(&mut lvs, &at_640[1].0).0.detection.is_some());
        for empty in [
            GrayImage::new(0, 0),
            GrayImage::new(1, 1),
            GrayImage::new(320, 0),
            GrayImage::new(3, 1000),
            GrayImage::new(320, 240),
        ] {
            let (out, acquired) = step(&mut lvs, &empty);
            assert_eq!((out.detection, acquired), (None, None));
        }
        let (_, acquired) = step(&mut lvs, &at_320[1].0);
        let e = testframes::center_error_px(acquired.as_ref(), at_320[1].1.as_ref().unwrap());
        assert!(e <= 3.0, "{acquired:?}");
    }
}
