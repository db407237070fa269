//! The whole Landing Vision System per frame: marker detection (ORB + matching + RANSAC), then
//! highlight/darken, the DSC to 3x3 and ghosting into the 9-value state. What the companion
//! runs in flight and training runs in simulation.
//!
//! Detection tracks: after a frame with a detection, the next frame is searched only around it
//! ([`MarkerDetector::track`], a fraction of the cost); when that fails, or there is no previous
//! detection, or the frame size changed, the whole frame is searched
//! ([`MarkerDetector::detect`], an acquisition) in the same frame. So a frame in which the
//! marker is lost costs a failed track plus a failed acquisition, and every frame until it is
//! found again costs an acquisition.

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
    /// Whether the detection came from tracking the previous frame's; false when a full-frame
    /// acquisition ran in this frame (whether or not it found the marker).
    pub tracked: bool,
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
            tracked: true,
        }
    }

    /// A frame `frames` after the last one that found the marker, itself finding nothing.
    pub fn lost_for(frames: u32) -> Self {
        Self {
            detection: None,
            frames_since_detection: frames,
            tracked: false,
            ..Self::found_at([0.0; 2])
        }
    }
}

/// The LVS with its per-flight memory (the previous detection, ghosting history, last state
/// with the UGV).
pub struct LandingVisionSystem {
    detector: MarkerDetector,
    params: StateParams,
    ghost: Ghosting,
    attention: Box<[f32; ATTENTION_SIDE_PX * ATTENTION_SIDE_PX]>,
    /// The previous frame's detection and that frame's size, if it had one.
    previous: Option<(Detection, (u32, u32))>,
}

impl LandingVisionSystem {
    pub fn new(template: MarkerTemplate, detector: DetectorParams, params: StateParams) -> Self {
        Self {
            detector: MarkerDetector::new(template, detector),
            ghost: Ghosting::new(&params),
            params,
            attention: Box::new([0.0; ATTENTION_SIDE_PX * ATTENTION_SIDE_PX]),
            previous: None,
        }
    }

    /// Runs the LVS on one frame: tracks the previous frame's detection if there is one (same
    /// frame size), else or if that fails acquires in the whole frame. Deterministic given the
    /// frames since the last [`LandingVisionSystem::reset`]; never panics.
    pub fn process(&mut self, frame: &GrayImage) -> LvsOutput {
        let size = frame.dimensions();
        let tracked = match self.previous {
            Some((previous, previous_size)) if previous_size == size => {
                self.detector.track(frame, &previous)
            }
            _ => None,
        };
        let is_tracked = tracked.is_some();
        let detection = tracked.or_else(|| self.detector.detect(frame));
        self.previous = detection.map(|d| (d, size));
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
            tracked: is_tracked,
        }
    }

    /// Forgets the flight so far (a new episode): the ghosting history and the previous
    /// detection, so the next frame is an acquisition.
    pub fn reset(&mut self) {
        self.ghost.reset();
        self.previous = None;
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

    #[test]
    fn tracks_a_landing_within_3_px_and_reacquires_after_the_marker_was_hidden() {
        let camera = Camera::wide(320, 240);
        let mut rng = ChaCha8Rng::seed_from_u64(31);
        let frames = landing(&mut rng, &camera, 36, 45.0, 170.0, 14..17);
        let mut lvs = lvs();
        let mut tracked = 0;
        for (i, (frame, pose)) in frames.iter().enumerate() {
            let out = lvs.process(frame);
            match pose {
                Some(p) if p.fully_visible(&camera) => {
                    let e = testframes::center_error_px(out.detection.as_ref(), p);
                    assert!(e <= 3.0, "frame {i}: centre off by {e:.1} px: {out:?}");
                }
                Some(_) => {}
                None => {
                    assert_eq!(out.detection, None, "frame {i}: the marker is hidden");
                    assert!(!out.tracked);
                    assert_eq!(out.frames_since_detection, i as u32 - 13);
                }
            }
            // An acquisition at the start and right after the hidden frames, tracking between.
            match i {
                0 | 14..=17 => assert!(!out.tracked, "frame {i}"),
                _ => tracked += usize::from(out.tracked),
            }
            if i == 17 {
                assert!(
                    out.detection.is_some(),
                    "reacquired after the hidden frames"
                );
                assert_eq!(out.frames_since_detection, 0);
            }
        }
        assert!(tracked >= 30, "{tracked} of 31 frames tracked");
    }

    #[test]
    fn reset_forgets_the_previous_detection_and_results_repeat() {
        let camera = Camera::wide(320, 240);
        let mut rng = ChaCha8Rng::seed_from_u64(32);
        let frames = landing(&mut rng, &camera, 3, 80.0, 84.0, 0..0);
        let mut a = lvs();
        let first = a.process(&frames[0].0);
        assert!(first.detection.is_some() && !first.tracked);
        let second = a.process(&frames[1].0);
        assert!(second.tracked, "{second:?}");
        a.reset();
        let after_reset = a.process(&frames[1].0);
        assert!(!after_reset.tracked, "reset forgets the previous detection");
        assert_eq!(after_reset, lvs().process(&frames[1].0), "as a fresh LVS");
        // The same frames give the same outputs.
        let mut b = lvs();
        a.reset();
        for (frame, _) in &frames {
            assert_eq!(a.process(frame), b.process(frame));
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
        assert!(lvs.process(&at_320[0].0).detection.is_some());
        // A new frame size: acquisition, not tracking in the old coordinates.
        let out = lvs.process(&at_640[0].0);
        assert!(!out.tracked);
        let e = testframes::center_error_px(out.detection.as_ref(), at_640[0].1.as_ref().unwrap());
        assert!(e <= 3.0, "{out:?}");
        assert!(lvs.process(&at_640[1].0).tracked);
        for empty in [
            GrayImage::new(0, 0),
            GrayImage::new(1, 1),
            GrayImage::new(320, 0),
            GrayImage::new(3, 1000),
            GrayImage::new(320, 240),
        ] {
            let out = lvs.process(&empty);
            assert_eq!(out.detection, None);
            assert!(!out.tracked);
        }
        let out = lvs.process(&at_320[1].0);
        let e = testframes::center_error_px(out.detection.as_ref(), at_320[1].1.as_ref().unwrap());
        assert!(e <= 3.0 && !out.tracked, "{out:?}");
    }
}
