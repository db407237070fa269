//! Finding the landing marker in a camera frame: ORB features, matched against a multi-scale
//! template of the marker, localised by a RANSAC homography and checked for sanity.
//!
//! ORB runs only where the marker may be, on a region resampled so that the marker is 50 to
//! 100 px wide there (a far marker is too small for ORB's 31 px patches at the frame's own
//! scale): around the previous detection when tracking ([`MarkerDetector::track`]), in the
//! candidate regions of an edge-density blob detector when acquiring ([`MarkerDetector::detect`],
//! see [`CandidateParams`]). The whole frame can still be searched as a fallback
//! (`DetectorParams::full_frame_search`).
//!
//! Coordinates are pixels with pixel centres on integers (as ORB's keypoints): the image covers
//! `[-0.5, w - 0.5] x [-0.5, h - 0.5]`. Template coordinates are pixels of the marker image given
//! to [`MarkerTemplate::from_image`] (its corners are at -0.5 and side - 0.5).

use image::GrayImage;

use crate::homography::{Point, QuadCheck, Ransac};
use crate::matching::{Match, Matcher};
use crate::orb::{Descriptor, Keypoint, Orb};

pub use candidates::{Candidate, CandidateParams};
pub use params::{DetectorParams, TrackParams};
pub use template::{MarkerTemplate, TemplateParams};

mod candidates;
mod params;
mod resample;
mod template;
#[doc(hidden)]
pub mod testframes;

/// One found marker.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    /// The marker's corners in the frame (projections of the template's corners, in the order of
    /// [`MarkerTemplate::corners_px`]), pixels; may lie outside the frame.
    pub corners_px: [[f32; 2]; 4],
    /// Bounding box of the corners, `[x0, y0, x1, y1]`, clipped to the frame's pixel centres
    /// `[0, w - 1] x [0, h - 1]`, pixels.
    pub bbox_px: [f32; 4],
    /// The marker centre projected through the homography (not the box centre), pixels; may lie
    /// outside the frame when the marker is cut by the frame edge.
    pub center_px: [f32; 2],
    /// Descriptor matches that passed the matcher.
    pub matches: usize,
    /// Matches consistent with the homography (RANSAC inliers).
    pub inliers: usize,
    /// `support x consistency`, in [0, 1]: `support = min(1, distinct inlier marker points /
    /// DetectorParams::confident_points)`, `consistency = inliers / matches`. 0 is never
    /// returned (no detection instead); about 0.5 and up is a well-supported detection.
    pub confidence: f32,
}

/// Where a searched image sits in the frame: searched pixel centre `(u, v)` is frame point
/// `(x0 - 0.5 + (u + 0.5) rx, y0 - 0.5 + (v + 0.5) ry)` (`rx`, `ry`: frame pixels per searched
/// pixel; see the resample module).
#[derive(Clone, Copy, Debug, PartialEq)]
struct RoiMap {
    x0: f64,
    y0: f64,
    rx: f64,
    ry: f64,
}

impl RoiMap {
    /// The frame itself.
    const IDENTITY: Self = Self {
        x0: 0.0,
        y0: 0.0,
        rx: 1.0,
        ry: 1.0,
    };

    fn to_frame(self, p: Point) -> Point {
        [
            self.x0 - 0.5 + (p[0] + 0.5) * self.rx,
            self.y0 - 0.5 + (p[1] + 0.5) * self.ry,
        ]
    }
}

/// What a region search is for, which picks its ORB.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Search {
    /// Near a previous detection ([`TrackParams::orb`]).
    Tracking,
    /// In a candidate region ([`DetectorParams::candidate_orb`]).
    Candidate,
}

/// A region search's frame region and resampling (see [`TrackParams`]).
#[derive(Clone, Copy, Debug)]
struct SearchRegion {
    region: resample::Region,
    /// The expected marker side, frame pixels.
    side_px: f64,
    /// Times the region is upscaled 2x (0: none).
    doublings: u32,
    /// Searched pixels per frame pixel.
    scale: f64,
}

/// A detection's corners, frame pixels, as the region search takes them.
fn corners_f64(detection: &Detection) -> [Point; 4] {
    detection
        .corners_px
        .map(|c| [f64::from(c[0]), f64::from(c[1])])
}

/// Which template descriptors a search matches against.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Views {
    /// Every rendering ([`MarkerTemplate::all`]).
    All,
    /// The straight views ([`MarkerTemplate::straight`]).
    Straight,
}

/// Finds the marker in frames; owns ORB and every per-frame buffer, so that after the first
/// frame of a size a detection allocates nothing.
#[derive(Debug, Clone)]
pub struct MarkerDetector {
    template: MarkerTemplate,
    params: DetectorParams,
    orb: Orb,
    /// ORB for tracking ROIs (`params.tracking.orb`).
    track_orb: Orb,
    /// ORB for candidate regions (`params.candidate_orb`).
    candidate_orb: Orb,
    matcher: Matcher,
    ransac: Ransac,
    keypoints: Vec<Keypoint>,
    descriptors: Vec<Descriptor>,
    matches: Vec<Match>,
    source: Vec<Point>,
    destination: Vec<Point>,
    inlier_groups: Vec<u32>,
    /// Pixels of the 2x upscaled frame (see `retry_upscaled_max_pixels`) or of the tracking ROI.
    resampled: Vec<u8>,
    /// The cropped ROI before a 2x upscale.
    crop: Vec<u8>,
    /// Scratch row of the 2x upscale.
    upscale_rows: Vec<u16>,
    area: resample::AreaScratch,
    finder: candidates::CandidateFinder,
    /// The current frame's candidate regions, best first.
    candidates: Vec<Candidate>,
}

impl MarkerDetector {
    /// A detector of `template` with `params`.
    pub fn new(template: MarkerTemplate, params: DetectorParams) -> Self {
        Self {
            orb: Orb::new(params.orb.clone()),
            track_orb: Orb::new(params.tracking.orb.clone()),
            candidate_orb: Orb::new(params.candidate_orb.clone()),
            matcher: Matcher::new(params.matching),
            ransac: Ransac::new(params.ransac),
            template,
            params,
            keypoints: Vec::new(),
            descriptors: Vec::new(),
            matches: Vec::new(),
            source: Vec::new(),
            destination: Vec::new(),
            inlier_groups: Vec::new(),
            resampled: Vec::new(),
            crop: Vec::new(),
            upscale_rows: Vec::new(),
            area: resample::AreaScratch::default(),
            finder: candidates::CandidateFinder::default(),
            candidates: Vec::new(),
        }
    }

    /// The template in use.
    pub fn template(&self) -> &MarkerTemplate {
        &self.template
    }

    /// The settings in use.
    pub fn params(&self) -> &DetectorParams {
        &self.params
    }

    /// Whether a frame of `w` x `h` can be searched at all.
    fn accepts(&self, w: u32, h: u32) -> bool {
        w > 0 && h > 0 && u64::from(w) * u64::from(h) <= self.params.max_frame_pixels
    }

    /// Finds the marker in `frame` (acquisition: no prior knowledge), or `None` if it is not
    /// there, not found with enough support, or the frame is empty or larger than
    /// `max_frame_pixels`. First the candidate regions ([`MarkerDetector::candidates`]), best
    /// first, each searched as tracking searches near a previous detection (resampled so that
    /// the marker is 50 to 100 px wide, see [`TrackParams`]): the first region that holds the
    /// marker gives the detection. Then, with `full_frame_search`, the whole frame (the frame
    /// ORB against every template descriptor), and small frames again upscaled (see
    /// `retry_upscaled_max_pixels`). Deterministic; never panics.
    pub fn detect(&mut self, frame: &GrayImage) -> Option<Detection> {
        let (w, h) = frame.dimensions();
        if !self.accepts(w, h) {
            return None;
        }
        self.find_candidates(frame);
        let candidates = std::mem::take(&mut self.candidates);
        let (expansion, window) = (
            self.params.candidate_expansion,
            self.params.candidate_window,
        );
        let found = candidates.iter().find_map(|c| {
            let r = c.side_px / 2.0;
            let [x, y] = c.center_px;
            let square = [
                [x - r, y - r],
                [x + r, y - r],
                [x + r, y + r],
                [x - r, y + r],
            ];
            self.search_near(frame, square, expansion, window, Search::Candidate)
        });
        self.candidates = candidates;
        if found.is_some() || !self.params.full_frame_search {
            return found;
        }
        if let Some(found) = self.acquire_at(frame, RoiMap::IDENTITY, w, h) {
            return Some(found);
        }
        if u64::from(w) * u64::from(h) > self.params.retry_upscaled_max_pixels {
            return None;
        }
        resample::upscale_2x(
            frame.as_raw(),
            w as usize,
            h as usize,
            &mut self.resampled,
            &mut self.upscale_rows,
        );
        let big = GrayImage::from_raw(2 * w, 2 * h, std::mem::take(&mut self.resampled))?;
        let half = RoiMap {
            rx: 0.5,
            ry: 0.5,
            ..RoiMap::IDENTITY
        };
        let found = self.acquire_at(&big, half, w, h);
        self.resampled = big.into_raw();
        found
    }

    /// The regions of `frame` that acquisition searches first, best first (see
    /// [`CandidateParams`]); empty for a frame the detector refuses.
    pub fn candidates(&mut self, frame: &GrayImage) -> &[Candidate] {
        let (w, h) = frame.dimensions();
        if self.accepts(w, h) {
            self.find_candidates(frame);
        } else {
            self.candidates.clear();
        }
        &self.candidates
    }

    fn find_candidates(&mut self, frame: &GrayImage) {
        let (w, h) = frame.dimensions();
        self.finder.find(
            frame.as_raw(),
            w as usize,
            h as usize,
            &self.params.candidates,
            &mut self.candidates,
        );
    }

    /// Finds the marker in `frame` near where it was in `previous` (a detection in the previous
    /// frame of the same size), or `None`. Searches only the region of interest described by
    /// [`TrackParams`]: the previous quadrilateral's bounding box expanded by `roi_expansion`
    /// plus margins, clipped to the frame, resampled so that the marker is about
    /// `working_side_px` wide (downscaled by area averaging when larger, upscaled 2x when
    /// narrower than `upscale_below_px`, else as it is), with the tracking ORB, matched against
    /// the straight template views of the sizes the marker can have there (if that finds nothing,
    /// the same features against every view of those sizes: an oblique marker); the result is in
    /// frame pixels as [`MarkerDetector::detect`]'s, with the same checks. A fraction of an
    /// acquisition's cost (see the `lvs` benchmark); when it fails the caller can acquire (as
    /// [`crate::LandingVisionSystem::acquire`] does, after the frame's output). Deterministic; never
    /// panics, whatever `previous` holds.
    pub fn track(&mut self, frame: &GrayImage, previous: &Detection) -> Option<Detection> {
        let tp = &self.params.tracking;
        let (expansion, window) = (tp.roi_expansion, tp.template_window);
        self.search_near(
            frame,
            corners_f64(previous),
            expansion,
            window,
            Search::Tracking,
        )
    }

    /// The frame pixels [`MarkerDetector::track`] reads for `previous` in a `w` x `h` frame:
    /// `[x0, y0, x1, y1)` (None when it would search nothing). A frame that holds the right
    /// pixels there and anything elsewhere tracks exactly as the whole frame does.
    pub fn tracking_region(&self, w: u32, h: u32, previous: &Detection) -> Option<[u32; 4]> {
        let expansion = self.params.tracking.roi_expansion;
        let r = self
            .search_region(w, h, corners_f64(previous), expansion, Search::Tracking)?
            .region;
        let corner = |a: usize, b: usize| u32::try_from(a + b).ok();
        Some([
            r.x0 as u32,
            r.y0 as u32,
            corner(r.x0, r.width)?,
            corner(r.y0, r.height)?,
        ])
    }

    /// Where and how [`MarkerDetector::search_near`] searches around `corners`: the frame
    /// region and its resampling.
    fn search_region(
        &self,
        w: u32,
        h: u32,
        corners: [Point; 4],
        expansion: f64,
        purpose: Search,
    ) -> Option<SearchRegion> {
        if !self.accepts(w, h) {
            return None;
        }
        let tp = &self.params.tracking;
        if !corners.iter().flatten().all(|v| v.is_finite()) {
            return None;
        }
        let side_px = (0..4)
            .map(|i| {
                let (a, b) = (corners[i], corners[(i + 1) % 4]);
                (a[0] - b[0]).hypot(a[1] - b[1])
            })
            .sum::<f64>()
            / 4.0;
        if side_px.is_nan() || side_px < self.params.min_side_px {
            return None;
        }
        // Searched pixels per frame pixel: doubled (at most `max_upscale` times in all) while the
        // marker is narrower than `upscale_below_px`, or down to `working_side_px`.
        let mut doublings = 0u32;
        while side_px * f64::from(1u32 << doublings) < tp.upscale_below_px
            && (1u32 << (doublings + 1)) <= tp.max_upscale.max(1)
        {
            doublings += 1;
        }
        let scale = if doublings > 0 {
            f64::from(1u32 << doublings)
        } else if side_px > tp.working_side_px {
            tp.working_side_px / side_px
        } else {
            1.0
        };
        if !(scale.is_finite() && scale > 0.0) {
            return None;
        }
        let (lo, hi) = corners.iter().fold(
            ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]),
            |(lo, hi), c| {
                (
                    [lo[0].min(c[0]), lo[1].min(c[1])],
                    [hi[0].max(c[0]), hi[1].max(c[1])],
                )
            },
        );
        // ORB keeps no keypoint within its border of the searched image: an upper bound of it
        // (the rotated 31 px pattern reaches patch / 2 x sqrt 2), in frame pixels.
        let orb = match purpose {
            Search::Tracking => self.track_orb.params(),
            Search::Candidate => self.candidate_orb.params(),
        };
        let border_px = (orb.edge_threshold_px as f64)
            .max((orb.patch_size_px as f64 / 2.0 * std::f64::consts::SQRT_2).ceil())
            / scale;
        // At least `min_margin_px` of room around the box outside ORB's border.
        let margin = tp.min_margin_px.max(0.0) + border_px;
        let span = |lo: f64, hi: f64, n: u32| {
            let (c, half) = ((lo + hi) / 2.0, (hi - lo) / 2.0);
            let half = (half * expansion).max(half + margin);
            // Pixel i covers [i - 0.5, i + 0.5).
            let first = (c - half + 0.5).floor().clamp(0.0, f64::from(n)) as usize;
            let end = (c + half + 0.5).ceil().clamp(0.0, f64::from(n)) as usize;
            (first, end.saturating_sub(first))
        };
        let (x0, width) = span(lo[0], hi[0], w);
        let (y0, height) = span(lo[1], hi[1], h);
        if width == 0 || height == 0 {
            return None;
        }
        Some(SearchRegion {
            region: resample::Region {
                x0,
                y0,
                width,
                height,
            },
            side_px,
            doublings,
            scale,
        })
    }

    /// Searches the region around `corners` (where the marker is expected, frame pixels): the
    /// quadrilateral's bounding box expanded by `expansion` (or by `min_margin_px` plus ORB's
    /// border if that is more), clipped to the frame and resampled as [`TrackParams`]
    /// describes, with the ORB of `purpose`, against the straight template views of the sides
    /// in `window` x the expected side, then every view of them.
    fn search_near(
        &mut self,
        frame: &GrayImage,
        corners: [Point; 4],
        expansion: f64,
        window: [f64; 2],
        purpose: Search,
    ) -> Option<Detection> {
        let (w, h) = frame.dimensions();
        let SearchRegion {
            region,
            side_px,
            doublings,
            scale,
        } = self.search_region(w, h, corners, expansion, purpose)?;
        let resample::Region {
            x0,
            y0,
            width,
            height,
        } = region;
        let orb = match purpose {
            Search::Tracking => self.track_orb.params().clone(),
            Search::Candidate => self.candidate_orb.params().clone(),
        };
        let (out_w, out_h) = if doublings > 0 {
            (width << doublings, height << doublings)
        } else if scale == 1.0 {
            (width, height)
        } else {
            let n = |len: usize| ((len as f64 * scale).round() as usize).clamp(1, len);
            (n(width), n(height))
        };
        let src = frame.as_raw();
        if doublings > 0 {
            resample::crop(src, w as usize, region, &mut self.crop);
            let (mut cw, mut ch) = (width, height);
            for i in 0..doublings {
                if i > 0 {
                    std::mem::swap(&mut self.crop, &mut self.resampled);
                }
                resample::upscale_2x(
                    &self.crop,
                    cw,
                    ch,
                    &mut self.resampled,
                    &mut self.upscale_rows,
                );
                (cw, ch) = (2 * cw, 2 * ch);
            }
        } else if scale == 1.0 {
            resample::crop(src, w as usize, region, &mut self.resampled);
        } else {
            resample::downscale_area(
                src,
                w as usize,
                region,
                out_w,
                out_h,
                &mut self.resampled,
                &mut self.area,
            );
        }
        let map = RoiMap {
            x0: x0 as f64,
            y0: y0 as f64,
            rx: width as f64 / out_w as f64,
            ry: height as f64 / out_h as f64,
        };
        // The marker's expected side in the ROI, and the template sides that can match it on
        // some level of the tracking ORB's pyramid.
        let expected_px = side_px * 2.0 / (map.rx + map.ry);
        let coarsest = f64::from(orb.scale_factor).powi(orb.n_levels as i32 - 1);
        let (lo_px, hi_px) = (expected_px / coarsest * window[0], expected_px * window[1]);
        let sizes = self.template.straight.sizes_between(lo_px, hi_px);
        let roi = GrayImage::from_raw(
            u32::try_from(out_w).ok()?,
            u32::try_from(out_h).ok()?,
            std::mem::take(&mut self.resampled),
        )?;
        let roi_orb = match purpose {
            Search::Tracking => &mut self.track_orb,
            Search::Candidate => &mut self.candidate_orb,
        };
        roi_orb.detect_and_compute(&roi, &mut self.keypoints, &mut self.descriptors);
        let roi_size = roi.dimensions();
        self.resampled = roi.into_raw();
        let mut found = self.locate(Views::Straight, sizes, map, roi_size, w, h);
        if found.is_none() {
            // Second chance, without a new ORB pass: every view of those sizes (an oblique
            // marker).
            let sizes = self.template.all.sizes_between(lo_px, hi_px);
            found = self.locate(Views::All, sizes, map, roi_size, w, h);
        }
        found
    }

    /// One acquisition pass on `image` (the frame, or its upscaled copy placed by `map`): the
    /// frame ORB, every template descriptor. The result in the pixels of the `frame_w` x
    /// `frame_h` frame.
    fn acquire_at(
        &mut self,
        image: &GrayImage,
        map: RoiMap,
        frame_w: u32,
        frame_h: u32,
    ) -> Option<Detection> {
        self.orb
            .detect_and_compute(image, &mut self.keypoints, &mut self.descriptors);
        let all = 0..self.template.all.descriptors.len();
        self.locate(Views::All, all, map, image.dimensions(), frame_w, frame_h)
    }

    /// Matches the keypoints found in an image of `image_size` (placed in the frame by `map`)
    /// against the template descriptors `range` of `views`, fits and checks the homography; the
    /// result in the pixels of the `frame_w` x `frame_h` frame.
    fn locate(
        &mut self,
        views: Views,
        range: std::ops::Range<usize>,
        map: RoiMap,
        image_size: (u32, u32),
        frame_w: u32,
        frame_h: u32,
    ) -> Option<Detection> {
        let (w, h) = image_size;
        let t = &self.template;
        let set = match views {
            Views::All => &t.all,
            Views::Straight => &t.straight,
        };
        let offset = range.start;
        self.matcher.match_into(
            &self.descriptors,
            &set.descriptors[range.clone()],
            Some(&set.groups[range]),
            &mut self.matches,
        );
        let p = &self.params;
        if self.matches.len() < p.min_points.max(4) {
            return None;
        }
        self.source.clear();
        self.destination.clear();
        for m in &self.matches {
            let k = &self.keypoints[m.frame_index];
            self.source
                .push(set.positions_px[offset + m.template_index]);
            self.destination
                .push([f64::from(k.x_px), f64::from(k.y_px)]);
        }
        let diagonal_px = f64::from(w).hypot(f64::from(h));
        let quad = QuadCheck {
            source_corners: t.corners_px(),
            min_side_px: p.min_side_px,
            max_side_px: p.max_side_diagonals * diagonal_px,
            max_side_ratio: p.max_side_ratio,
        };
        let fit = self
            .ransac
            .fit(&self.source, &self.destination, Some(&quad))?;
        let corners = quad.project(&fit.homography)?.map(|c| map.to_frame(c));
        let center = map.to_frame(fit.homography.apply(t.center_px())?);

        // Distinct marker points among the inliers, and how far they spread over the marker.
        self.inlier_groups.clear();
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for (m, &inlier) in self.matches.iter().zip(self.ransac.inlier_mask()) {
            if inlier {
                let i = offset + m.template_index;
                self.inlier_groups.push(set.groups[i]);
                let s = set.positions_px[i];
                for a in 0..2 {
                    lo[a] = lo[a].min(s[a]);
                    hi[a] = hi[a].max(s[a]);
                }
            }
        }
        self.inlier_groups.sort_unstable();
        self.inlier_groups.dedup();
        let points = self.inlier_groups.len();
        let spread = (hi[0] - lo[0]).min(hi[1] - lo[1]) / t.side_px;
        if points < p.min_points || spread.is_nan() || spread < p.min_spread {
            return None;
        }

        let support = (points as f64 / p.confident_points.max(1) as f64).min(1.0);
        let consistency = fit.inliers as f64 / self.matches.len() as f64;
        let (x_max, y_max) = (f64::from(frame_w - 1), f64::from(frame_h - 1));
        let xs = corners.map(|c| c[0]);
        let ys = corners.map(|c| c[1]);
        let fold_min = |v: [f64; 4]| v.iter().copied().fold(f64::INFINITY, f64::min);
        let fold_max = |v: [f64; 4]| v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        let bbox = [
            fold_min(xs).clamp(0.0, x_max),
            fold_min(ys).clamp(0.0, y_max),
            fold_max(xs).clamp(0.0, x_max),
            fold_max(ys).clamp(0.0, y_max),
        ];
        Some(Detection {
            corners_px: corners.map(|c| [c[0] as f32, c[1] as f32]),
            bbox_px: bbox.map(|v| v as f32),
            center_px: [center[0] as f32, center[1] as f32],
            matches: self.matches.len(),
            inliers: fit.inliers,
            confidence: (support * consistency) as f32,
        })
    }
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use image::Luma;

    use super::template::DescriptorSet;
    use super::*;
    use crate::marker::{generate, MARKER_SIDE_M};
    use crate::LvsError;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use testframes::{center_error_px, Pose};

    const FRAME_W: u32 = 320;
    const FRAME_H: u32 = 240;
    /// Focal length of a 120° horizontal field of view over 320 px, pixels.
    const FOCAL_PX: f64 = 160.0 / 1.732_050_807_568_877_2;

    fn template() -> &'static MarkerTemplate {
        testframes::template()
    }

    fn detector() -> MarkerDetector {
        MarkerDetector::new(template().clone(), DetectorParams::default())
    }

    /// The tests' camera: 320x240, 120° wide.
    const CAMERA: testframes::Camera = testframes::Camera {
        width_px: FRAME_W,
        height_px: FRAME_H,
        focal_px: FOCAL_PX,
    };

    /// [`testframes::pose`] for [`CAMERA`].
    fn pose(rng: &mut ChaCha8Rng, size_px: f64, yaw_deg: f64, tilt_deg: f64) -> Pose {
        testframes::pose(rng, &CAMERA, size_px, yaw_deg, tilt_deg)
    }

    /// [`testframes::frame`] for [`CAMERA`].
    fn frame(rng: &mut ChaCha8Rng, pose: Option<&Pose>) -> GrayImage {
        testframes::frame(rng, &CAMERA, pose)
    }

    #[test]
    fn finds_the_marker_at_any_rotation_tilted_40_to_200_px_within_3_px() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let mut det = detector();
        let n = 24;
        let mut found = 0;
        for i in 0..n {
            let size = 40.0 + 160.0 * (i as f64 / (n - 1) as f64);
            let (yaw, tilt) = (rng.random_range(0.0..360.0), rng.random_range(0.0..20.0));
            let p = pose(&mut rng, size, yaw, tilt);
            let f = frame(&mut rng, Some(&p));
            let d = det.detect(&f);
            if let Some(d) = &d {
                let e = center_error_px(Some(d), &p);
                assert!(
                    e <= 3.0,
                    "frame {i}, {size:.0} px: centre off by {e:.1} px: {d:?}"
                );
                assert!((0.0..=1.0).contains(&d.confidence) && d.confidence > 0.0);
                assert!(d.inliers <= d.matches);
                assert!(d.bbox_px[0] <= d.bbox_px[2] && d.bbox_px[1] <= d.bbox_px[3]);
                assert!(
                    d.bbox_px[2] <= (FRAME_W - 1) as f32 && d.bbox_px[3] <= (FRAME_H - 1) as f32
                );
                found += 1;
            }
        }
        assert!(found >= n * 9 / 10, "found {found} of {n}");
    }

    #[test]
    fn finds_nothing_in_frames_without_the_marker() {
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let mut det = detector();
        for i in 0..40 {
            let f = frame(&mut rng, None);
            assert_eq!(det.detect(&f), None, "false detection in frame {i}");
        }
    }

    #[test]
    fn detection_is_deterministic() {
        let mut rng = ChaCha8Rng::seed_from_u64(13);
        let p = pose(&mut rng, 120.0, 33.0, 12.0);
        let f = frame(&mut rng, Some(&p));
        let a = detector().detect(&f);
        let mut det = detector();
        let _ = det.detect(&frame(&mut rng, None));
        assert!(a.is_some());
        assert_eq!(a, det.detect(&f));
    }

    #[test]
    fn bad_frames_give_none_and_never_panic() {
        let mut det = detector();
        assert_eq!(det.detect(&GrayImage::new(0, 0)), None);
        assert_eq!(det.detect(&GrayImage::new(1, 1)), None);
        assert_eq!(det.detect(&GrayImage::new(320, 0)), None);
        assert_eq!(det.detect(&GrayImage::new(3, 1000)), None);
        assert_eq!(det.detect(&GrayImage::new(320, 240)), None, "all black");
        assert_eq!(
            det.detect(&GrayImage::from_pixel(320, 240, Luma([255]))),
            None,
            "all white"
        );
        let flat = GrayImage::from_pixel(100, 100, Luma([77]));
        assert_eq!(det.detect(&flat), None);
        assert_eq!(
            det.detect(&GrayImage::new(5000, 4000)),
            None,
            "above max_frame_pixels"
        );
        // Still works afterwards.
        let mut rng = ChaCha8Rng::seed_from_u64(14);
        let p = pose(&mut rng, 150.0, 200.0, 5.0);
        assert!(center_error_px(det.detect(&frame(&mut rng, Some(&p))).as_ref(), &p) <= 3.0);
    }

    /// The full-frame search alone (no candidate regions), with or without the upscaled retry.
    fn full_frame_detector(retry_upscaled_max_pixels: u64) -> MarkerDetector {
        let params = DetectorParams {
            candidates: CandidateParams {
                max_candidates: 0,
                ..CandidateParams::default()
            },
            full_frame_search: true,
            retry_upscaled_max_pixels,
            ..DetectorParams::default()
        };
        MarkerDetector::new(template().clone(), params)
    }

    #[test]
    fn finds_a_far_25_px_marker_in_a_candidate_region_and_through_the_upscaled_retry() {
        let mut rng = ChaCha8Rng::seed_from_u64(15);
        let mut by_candidates = detector();
        let mut full_frame = full_frame_detector(320 * 240);
        let (mut found, mut found_full) = (0, 0);
        for _ in 0..6 {
            let (yaw, tilt) = (rng.random_range(0.0..360.0), rng.random_range(0.0..10.0));
            let p = pose(&mut rng, 25.0, yaw, tilt);
            let f = frame(&mut rng, Some(&p));
            for (det, count) in [
                (&mut by_candidates, &mut found),
                (&mut full_frame, &mut found_full),
            ] {
                if let Some(d) = det.detect(&f) {
                    assert!(center_error_px(Some(&d), &p) <= 3.0, "{d:?}");
                    assert!(
                        d.bbox_px[2] <= (FRAME_W - 1) as f32
                            && d.bbox_px[3] <= (FRAME_H - 1) as f32
                    );
                    *count += 1;
                }
            }
        }
        assert!(found >= 5, "found {found} of 6 in candidate regions");
        assert!(
            found_full >= 4,
            "found {found_full} of 6 in the whole frame"
        );
        let p = pose(&mut rng, 25.0, 10.0, 0.0);
        let f = frame(&mut rng, Some(&p));
        assert_eq!(
            full_frame_detector(0).detect(&f),
            None,
            "too small for one full-frame pass"
        );
        assert!(center_error_px(detector().detect(&f).as_ref(), &p) <= 3.0);
    }

    #[test]
    fn without_candidates_or_full_frame_search_nothing_is_searched() {
        let mut rng = ChaCha8Rng::seed_from_u64(16);
        let p = pose(&mut rng, 80.0, 30.0, 5.0);
        let f = frame(&mut rng, Some(&p));
        let mut none = MarkerDetector::new(
            template().clone(),
            DetectorParams {
                candidates: CandidateParams {
                    max_candidates: 0,
                    ..CandidateParams::default()
                },
                ..DetectorParams::default()
            },
        );
        assert_eq!(none.detect(&f), None);
        assert!(none.candidates(&f).is_empty());
        let mut det = detector();
        let candidates = det.candidates(&f).to_vec();
        assert!(!candidates.is_empty() && candidates.len() <= 3);
        assert!(candidates.windows(2).all(|c| c[0].score >= c[1].score));
        assert!(det.candidates(&GrayImage::new(0, 0)).is_empty());
        assert!(center_error_px(det.detect(&f).as_ref(), &p) <= 3.0);
    }

    #[test]
    fn template_covers_the_marker_at_every_scale() {
        let t = template();
        assert!(t.len() > 500, "{} template features", t.len());
        assert!(!t.is_empty());
        let groups = t.all.groups.iter().max().map_or(0, |g| g + 1) as usize;
        assert!(
            groups < t.len() && groups > 150,
            "{groups} groups of {}",
            t.len()
        );
        assert!(t
            .all
            .positions_px
            .iter()
            .all(|p| p.iter().all(|c| (-0.5..599.5).contains(c))));
        assert_eq!(t.corners_px()[2], [599.5, 599.5]);
        assert_eq!(t.center_px(), [299.5, 299.5]);
        assert_eq!(t.side_m(), MARKER_SIDE_M);
    }

    #[test]
    fn bad_marker_images_give_clear_errors() {
        let err = |r: Result<MarkerTemplate, LvsError>| r.expect_err("should fail").to_string();
        assert_eq!(
            err(MarkerTemplate::from_image(&GrayImage::new(60, 40), 0.6)),
            "marker image: 60x40 px, but the marker must be square"
        );
        assert!(err(MarkerTemplate::from_image(&GrayImage::new(8, 8), 0.6)).contains("8 px wide"));
        let blank = GrayImage::from_pixel(600, 600, Luma([255]));
        let m = err(MarkerTemplate::from_image(&blank, 0.6));
        assert!(
            m.starts_with("marker image: only ")
                && m.contains("points over all template sizes, at least 32"),
            "{m}"
        );
        assert!(err(MarkerTemplate::from_image(&generate(120), f64::NAN)).contains("NaN m"));
        let bad_sides = TemplateParams {
            render_sides_px: vec![],
            ..TemplateParams::default()
        };
        assert!(err(MarkerTemplate::from_image_with(
            &generate(120),
            0.6,
            &bad_sides
        ))
        .contains("render_sides_px"));
        let bad_margin = TemplateParams {
            margin_px: u32::MAX,
            ..TemplateParams::default()
        };
        assert!(err(MarkerTemplate::from_image_with(
            &generate(120),
            0.6,
            &bad_margin
        ))
        .contains("margin_px"));
        let bad_tilt = TemplateParams {
            view_tilts_deg: vec![f64::NAN],
            ..TemplateParams::default()
        };
        assert!(err(MarkerTemplate::from_image_with(
            &generate(120),
            0.6,
            &bad_tilt
        ))
        .contains("view_tilts_deg"));

        let missing = Path::new("models/no-such-marker.png");
        let m = err(MarkerTemplate::load(missing, 0.6));
        assert!(
            m.starts_with("marker image models/no-such-marker.png: cannot read ("),
            "{m}"
        );
        let corrupt =
            std::env::temp_dir().join(format!("lvs-corrupt-marker-{}.png", std::process::id()));
        std::fs::write(&corrupt, b"\x89PNG\r\n\x1a\n but then not a PNG at all")
            .expect("temp file");
        let m = err(MarkerTemplate::load(&corrupt, 0.6));
        let _ = std::fs::remove_file(&corrupt);
        assert!(m.contains(": not a PNG or JPEG ("), "{m}");
        assert!(!m.contains('\n'), "one line: {m}");
        let text = std::env::temp_dir().join(format!("lvs-text-marker-{}.png", std::process::id()));
        std::fs::write(&text, b"hello").expect("temp file");
        let m = err(MarkerTemplate::load(&text, 0.6));
        let _ = std::fs::remove_file(&text);
        assert!(
            m.contains(": not a PNG or JPEG (") && !m.contains('\n'),
            "{m}"
        );
    }

    #[test]
    fn loads_the_shipped_marker() {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/marker.png");
        let t = MarkerTemplate::load(&path, MARKER_SIDE_M).expect("models/marker.png");
        assert_eq!(t.len(), template().len());
    }

    fn max_corner_gap_px(a: &Detection, b: &Detection) -> f32 {
        a.corners_px
            .iter()
            .zip(&b.corners_px)
            .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
            .fold(0.0, f32::max)
    }

    #[test]
    fn tracking_finds_the_moved_marker_as_acquisition_does() {
        let mut rng = ChaCha8Rng::seed_from_u64(21);
        let mut det = detector();
        let (mut tracked, mut both, mut tried) = (0, 0, 0);
        // Small (upscaled ROI), native and large (downscaled ROI) markers.
        for size in [30.0, 45.0, 70.0, 100.0, 140.0, 180.0] {
            for _ in 0..2 {
                let p = testframes::pair(&mut rng, &CAMERA, size, 15.0, 3.0, 1.03, 2.0);
                let Some(first) = det.detect(&p.frames[0]) else {
                    continue;
                };
                tried += 1;
                let t = det.track(&p.frames[1], &first);
                if t.is_none() {
                    eprintln!(
                        "{size} px: not tracked; first {first:?}; acquired {:?}",
                        det.detect(&p.frames[1])
                    );
                }
                if let Some(t) = &t {
                    let e = center_error_px(Some(t), &p.second);
                    assert!(
                        e <= 3.0,
                        "{size} px: tracked centre off by {e:.1} px: {t:?}"
                    );
                    assert!(t.inliers <= t.matches && t.confidence > 0.0);
                    assert!(t.bbox_px[2] <= (FRAME_W - 1) as f32);
                    assert!(t.bbox_px[3] <= (FRAME_H - 1) as f32);
                    tracked += 1;
                }
                if let (Some(t), Some(a)) = (&t, det.detect(&p.frames[1])) {
                    both += 1;
                    let dc =
                        (t.center_px[0] - a.center_px[0]).hypot(t.center_px[1] - a.center_px[1]);
                    assert!(
                        dc <= 1.0,
                        "{size} px: tracked and acquired centres {dc:.2} px apart"
                    );
                    // Corners are extrapolated from the points inside: a looser agreement, and
                    // none for a marker cut by the frame edge.
                    let gap = max_corner_gap_px(t, &a);
                    assert!(
                        !p.second.fully_visible(&CAMERA)
                            || f64::from(gap) <= 2.0f64.max(0.1 * size),
                        "{size} px: corners {gap:.2} px apart"
                    );
                }
            }
        }
        assert!(tried >= 10, "acquired only {tried} first frames");
        assert!(tracked == tried, "tracked {tracked} of {tried}");
        assert!(both >= tried - 2, "both found in {both} of {tried}");
    }

    #[test]
    fn tracking_finds_nothing_where_the_marker_is_gone_and_is_deterministic() {
        let mut rng = ChaCha8Rng::seed_from_u64(22);
        let mut det = detector();
        let p = testframes::pair(&mut rng, &CAMERA, 80.0, 10.0, 2.0, 1.0, 1.0);
        let first = det.detect(&p.frames[0]).expect("acquired");
        let a = det.track(&p.frames[1], &first);
        assert!(a.is_some());
        let _ = det.track(&frame(&mut rng, None), &first);
        assert_eq!(a, det.track(&p.frames[1], &first));
        assert_eq!(a, detector().track(&p.frames[1], &first));
        for i in 0..6 {
            assert_eq!(
                det.track(&frame(&mut rng, None), &first),
                None,
                "ground {i}"
            );
        }
    }

    #[test]
    fn tracking_never_panics_on_odd_inputs() {
        let mut rng = ChaCha8Rng::seed_from_u64(23);
        let mut det = detector();
        let p = testframes::pair(&mut rng, &CAMERA, 60.0, 10.0, 2.0, 1.0, 1.0);
        let good = det.detect(&p.frames[0]).expect("acquired");
        let with = |corners: [[f32; 2]; 4]| Detection {
            corners_px: corners,
            ..good
        };
        let square = |x: f32, y: f32, s: f32| [[x, y], [x + s, y], [x + s, y + s], [x, y + s]];
        let odd = [
            with([[f32::NAN; 2]; 4]),
            with([[f32::INFINITY, 0.0]; 4]),
            with([[10.0, 10.0]; 4]),
            with(square(-5000.0, -5000.0, 100.0)),
            with(square(1e30, 1e30, 1e30)),
            with(square(-1e30, -1e30, 2e30)),
            with(square(0.0, 0.0, 1e9)),
            with(square(300.0, 200.0, 3000.0)),
            with(square(-50.0, -50.0, 60.0)),
            with(square(319.0, 239.0, 0.5)),
            with(square(100.0, 100.0, -60.0)),
        ];
        let frames = [
            p.frames[1].clone(),
            GrayImage::new(0, 0),
            GrayImage::new(1, 1),
            GrayImage::new(3, 1000),
            GrayImage::new(2000, 3),
            GrayImage::from_pixel(64, 48, Luma([200])),
            GrayImage::new(5000, 4000),
        ];
        for f in &frames {
            for d in odd.iter().chain([&good]) {
                let _ = det.track(f, d);
            }
        }
        assert_eq!(det.track(&GrayImage::new(0, 0), &good), None);
        assert_eq!(det.track(&GrayImage::new(5000, 4000), &good), None);
        // Still tracks afterwards.
        let t = det.track(&p.frames[1], &good);
        assert!(center_error_px(t.as_ref(), &p.second) <= 3.0, "{t:?}");
    }

    #[test]
    fn template_sizes_are_contiguous_and_straight_views_a_subset() {
        let t = template();
        for set in [&t.all, &t.straight] {
            let mut next = 0;
            for s in &set.sizes {
                assert_eq!(s.start, next);
                next = s.end;
            }
            assert_eq!(next, set.descriptors.len());
            assert_eq!(set.groups.len(), set.descriptors.len());
            assert_eq!(set.positions_px.len(), set.descriptors.len());
        }
        // Up to 128 px the tilted views add four renderings a size; above, only straight ones.
        let count = |set: &DescriptorSet, i: usize| set.sizes[i].end - set.sizes[i].start;
        assert!(count(&t.straight, 6) < count(&t.all, 6) / 3);
        assert_eq!(count(&t.straight, 15), count(&t.all, 15));
        assert!(t
            .straight
            .descriptors
            .iter()
            .all(|d| t.all.descriptors.contains(d)));
        // Sides 86, 104 and 124 lie in [80, 125]; nothing in [1000, 2000] but 372 is nearest.
        let r = t.straight.sizes_between(80.0, 125.0);
        assert_eq!(
            (r.start, r.end),
            (t.straight.sizes[7].start, t.straight.sizes[9].end)
        );
        let r = t.straight.sizes_between(1000.0, 2000.0);
        assert_eq!(
            (r.start, r.end),
            (t.straight.sizes[15].start, t.straight.sizes[15].end)
        );
        let r = t.straight.sizes_between(1.0, 2.0);
        assert_eq!(
            (r.start, r.end),
            (t.straight.sizes[0].start, t.straight.sizes[0].end)
        );
        assert_eq!(
            t.straight.sizes_between(f64::NAN, f64::NAN).len(),
            t.straight.sizes[0].end - t.straight.sizes[0].start
        );
    }
}
