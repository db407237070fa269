//! Landing Vision System (LVS) of the paper (section 3.1): the marker, ORB features, matching
//! against the marker and its localisation by RANSAC homography (`detect`); highlight/darken,
//! the depthwise separable convolution to 3x3 and ghosting (`state`); the whole per-frame
//! pipeline (`pipeline`); the marker's track (`track`), the named observation layouts
//! (`layout`) and a real lens's calibration and rectification (`lens`). Vision only: the camera
//! frames' wire format is `mavwire::lvsf`.
//!
//! Pure functions on images, no clock; the file accesses are [`MarkerTemplate::load`] and
//! [`lens::Calibration::load`].

pub mod detect;
mod error;
pub mod homography;
pub mod layout;
pub mod lens;
pub mod marker;
pub mod matching;
pub mod orb;
pub mod pipeline;
pub mod state;
pub mod track;

pub use detect::{Detection, DetectorParams, MarkerDetector, MarkerTemplate, TemplateParams};
pub use error::LvsError;
pub use pipeline::{LandingVisionSystem, LvsOutput};
