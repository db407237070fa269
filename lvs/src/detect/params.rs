//! The detector's settings: acquisition ([`DetectorParams`]) and tracking ([`TrackParams`]).

use super::CandidateParams;
use crate::homography::RansacParams;
use crate::matching::MatchParams;
use crate::orb::OrbParams;

/// Detector settings. `Default` is tuned on rendered 640x480 frames of a 120° downward camera
/// (the `lvs_resolution` benchmark of `sitl`) and the synthetic frames of the tests.
#[derive(Clone, Debug, PartialEq)]
pub struct DetectorParams {
    /// ORB settings for frames. Default: OpenCV's, with 1000 features (the marker has to win
    /// its share against a cluttered ground) and a 16 px edge threshold (raised by ORB to what
    /// its patch needs) so the marker is found nearer the frame edge.
    pub orb: OrbParams,
    /// Matching settings. Default [`MatchParams::default`] (ratio 0.8, 64 bits, cross check).
    pub matching: MatchParams,
    /// RANSAC settings. Default [`RansacParams::default`] (3 px, 2000 iterations, fixed seed).
    pub ransac: RansacParams,
    /// Fewest distinct marker points among the inliers (one marker corner matched at several
    /// scales counts once). Default 8: below that false detections in clutter become likely.
    pub min_points: usize,
    /// Shortest accepted side of the projected marker, pixels. Default 8.
    pub min_side_px: f64,
    /// Longest accepted side of the projected marker, in frame diagonals. Default 3.
    pub max_side_diagonals: f64,
    /// Largest accepted ratio of the longest to the shortest projected side. Default 3
    /// (a square tilted 60° and seen at the frame edge of a 120° lens stays under it).
    pub max_side_ratio: f64,
    /// The inliers' marker positions must span at least this fraction of the marker side in
    /// both axes. Default 0.25: a handful of matches on one spot is not a marker.
    pub min_spread: f64,
    /// Distinct inlier points at which `support` (see [`Detection::confidence`]) is 1.
    /// Default 30.
    pub confident_points: usize,
    /// Frames with more pixels than this are refused (no detection). Default 4096 x 4096.
    pub max_frame_pixels: u64,
    /// With `full_frame_search`, a frame with at most this many pixels in which nothing is
    /// found is searched again upscaled 2x (bilinear), so that a far, small marker fits ORB's
    /// 31 px patch: at 320x240
    /// this lifts 30 px markers from 20 % to 94 % and 20 px ones from 0 to 48 % (see the report
    /// test), with no false detection more. Costs a second, 4x larger pass on frames where the
    /// marker is not found (about 3x the time of a single pass); 0 disables. Default 320 x 240.
    pub retry_upscaled_max_pixels: u64,
    /// How [`MarkerDetector::track`] searches near a previous detection.
    pub tracking: TrackParams,
    /// How acquisition ([`MarkerDetector::detect`]) finds the regions it searches first.
    pub candidates: CandidateParams,
    /// Each candidate region is searched as tracking searches near a previous detection (see
    /// [`TrackParams`]), the candidate's window standing for the marker: its box expanded by
    /// this. Default 1.6.
    pub candidate_expansion: f64,
    /// The template sides matched in a candidate region, as factors of the window side (as
    /// [`TrackParams::template_window`]; the lower bound applies at the coarsest of
    /// `candidate_orb`'s levels). Default [0.75, 1.35]: the window side is the marker's size only
    /// to within the window step and the perspective; [0.6, 1.6] found the same markers on
    /// 200 rendered 640x480 views at a third more acquisition time (median 6.3 vs 4.7 ms).
    pub candidate_window: [f64; 2],
    /// ORB settings for candidate regions. Default: 300 features on 3 levels (the marker's
    /// size is known only roughly), edge threshold 16 as for frames: on 200 rendered 640x480
    /// views it finds 8 of the 10 markers that 150 features on one level (tracking's) miss.
    pub candidate_orb: OrbParams,
    /// Whether acquisition searches the whole frame when no candidate region holds the marker.
    /// Default false: on rendered 640x480 views a candidate region holds the marker in every
    /// view, and the full-frame pass costs 20-28 ms on every frame without the marker.
    pub full_frame_search: bool,
}

/// Tracking settings: [`MarkerDetector::track`] searches only a region of interest (ROI) around
/// the previous detection, resampled so that the marker there is about `working_side_px` wide,
/// with its own ORB, against only the straight template views of the sizes the marker can have
/// there (then, if that fails, every view of those sizes with the same features).
///
/// The defaults were chosen on the `detection` and `lvs` benchmarks (640x480,
/// one core): 150 ROI features on one level and a 100 px working side track as reliably as
/// 300 features on two levels and 120 px (each of 30 to 400 px markers, 4 to 32 px steps,
/// 10 % scale steps, 15° turns, 40° tilts: 95-100 % of frames tracked, the misses caught by the
/// acquisition that follows), at about half the time (ORB's cost grows with the features).
#[derive(Clone, Debug, PartialEq)]
pub struct TrackParams {
    /// The ROI is the previous marker quadrilateral's bounding box scaled by this about its
    /// centre, or the box plus `min_margin_px` and ORB's border on each side if that is larger,
    /// clipped to the frame: the marker may move by (factor - 1) / 2 of its width (at least
    /// `min_margin_px`) between frames and still lie wholly where ORB looks. Default 1.6.
    pub roi_expansion: f64,
    /// Least room around the previous box, outside ORB's border, frame pixels. Default 8.
    pub min_margin_px: f64,
    /// A marker wider than this (the previous quadrilateral's mean side) is searched downscaled
    /// (area average) to this width, pixels. Default 100.
    pub working_side_px: f64,
    /// A marker narrower than this is searched upscaled 2x (bilinear), and again 2x while it
    /// is still narrower, up to `max_upscale` in all, pixels. Default 50: markers of 25 to 50 px
    /// are searched at 50 to 100 px, of 12.5 to 25 px at 50 to 100 px (4x), wider ones as they
    /// are up to `working_side_px`.
    pub upscale_below_px: f64,
    /// The largest upscale, a power of two (1: never upscale). Default 4.
    pub max_upscale: u32,
    /// The template sides matched, as factors of the marker's expected side in the ROI: from
    /// `[0]` x that side at ORB's coarsest level (side / scale_factor^(n_levels - 1)) up to
    /// `[1]` x that side. Default [0.8, 1.25]: the template sides step by 1.2, the marker may
    /// shrink or grow between frames, and perspective changes the scale across it ([0.85, 1.2]
    /// lost a few frames in the report).
    pub template_window: [f64; 2],
    /// ORB settings for the ROI. Default: 150 features (the ROI is mostly marker) on one level
    /// (the marker's size is known), edge threshold 16 as for frames.
    pub orb: OrbParams,
}

impl Default for TrackParams {
    fn default() -> Self {
        Self {
            roi_expansion: 1.6,
            min_margin_px: 8.0,
            working_side_px: 100.0,
            upscale_below_px: 50.0,
            max_upscale: 4,
            template_window: [0.8, 1.25],
            orb: OrbParams {
                n_features: 150,
                n_levels: 1,
                edge_threshold_px: 16,
                ..OrbParams::default()
            },
        }
    }
}

impl Default for DetectorParams {
    fn default() -> Self {
        Self {
            orb: OrbParams {
                n_features: 1000,
                edge_threshold_px: 16,
                ..OrbParams::default()
            },
            matching: MatchParams::default(),
            ransac: RansacParams::default(),
            min_points: 8,
            min_side_px: 8.0,
            max_side_diagonals: 3.0,
            max_side_ratio: 3.0,
            min_spread: 0.25,
            confident_points: 30,
            max_frame_pixels: 4096 * 4096,
            retry_upscaled_max_pixels: 320 * 240,
            tracking: TrackParams::default(),
            candidates: CandidateParams::default(),
            candidate_expansion: 1.6,
            candidate_window: [0.75, 1.35],
            candidate_orb: OrbParams {
                n_features: 300,
                n_levels: 3,
                edge_threshold_px: 16,
                ..OrbParams::default()
            },
            full_frame_search: false,
        }
    }
}
