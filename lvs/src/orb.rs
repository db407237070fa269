//! ORB features (Rublee et al. 2011) as OpenCV's `cv::ORB` computes them, in pure Rust: an image
//! pyramid, FAST-9 corners with non-maximum suppression, Harris ranking with a per-level quota,
//! intensity-centroid orientation and 256-bit steered BRIEF on the smoothed level.
//!
//! The pipeline follows OpenCV's ORB step for step and reproduces its arithmetic: the pyramid
//! is OpenCV's bilinear `INTER_LINEAR_EXACT` resize bit for bit; FAST, its suppression, the
//! per-level quotas and the Harris response use its definitions and normalisation; the
//! orientation goes through its `fastAtan2`; descriptors sample the level smoothed by the 7x7
//! σ = 2 Gaussian exactly as ORB's call computes it, with its learned `bit_pattern_31`. On the
//! benchmark frames (`scripts/bench/orb_compare`) every keypoint and every descriptor bit agrees
//! with OpenCV 5.1's. Deliberate differences: the output is sorted strongest first (OpenCV
//! orders by level) and cut to `n_features` when the rounded level quotas exceed it, and an
//! edge threshold too small for the patch is raised (OpenCV samples its reflected padding).
//!
//! [`Orb`] owns its pyramid and scratch buffers: after the first frame of a given size, a frame
//! allocates nothing (the caller's output vectors are reused too).

mod describe;
mod fast;
mod pattern;
mod pyramid;

use image::GrayImage;

use describe::{Brief, Disc, HARRIS_REACH_PX};
use fast::{Corner, FastScratch, CIRCLE_RADIUS_PX};
use pyramid::{Blur, ResizeScratch};

/// A 256-bit steered BRIEF descriptor: bit `i` is bit `i % 8` of byte `i / 8`.
pub type Descriptor = [u8; 32];

/// One ORB keypoint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoint {
    /// Column in the full-resolution (level 0) image, pixels.
    pub x_px: f32,
    /// Row in the full-resolution (level 0) image, pixels.
    pub y_px: f32,
    /// Pyramid level the keypoint was found at (0 = full resolution).
    pub level: u8,
    /// Size of a level pixel in full-resolution pixels: `scale_factor^level`.
    pub scale: f32,
    /// Orientation of the intensity centroid, radians in `[0, 2π)`, from the image x axis towards
    /// +y (image rows grow downwards, so this turns clockwise on screen).
    pub angle_rad: f32,
    /// Harris corner response (OpenCV's normalisation); larger is stronger.
    pub response: f32,
}

/// ORB parameters. `Default` is OpenCV's `ORB::create()` defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct OrbParams {
    /// Most keypoints returned per image; split over the levels in proportion to level area.
    /// Default 500.
    pub n_features: usize,
    /// Ratio between the sides of consecutive pyramid levels; must be finite and above 1.
    /// Default 1.2.
    pub scale_factor: f32,
    /// Number of pyramid levels, 1 to [`OrbParams::MAX_LEVELS`]. Default 8.
    pub n_levels: usize,
    /// FAST intensity threshold: circle pixels must differ from the centre by more than this.
    /// Default 20.
    pub fast_threshold: u8,
    /// Side of the square patch described by BRIEF and used for the orientation, pixels, 2 to
    /// [`OrbParams::MAX_PATCH_SIZE_PX`]. 31 uses OpenCV's learned pattern; other sizes use
    /// OpenCV's seeded random pattern. Default 31.
    pub patch_size_px: usize,
    /// Keypoints closer than this to a level's border are dropped, pixels. Raised if needed so
    /// the patch, the rotated pattern and the Harris window fit in the level (where OpenCV would
    /// sample its reflected padding instead). Default 31.
    pub edge_threshold_px: usize,
    /// Harris `k` in `det(M) - k trace(M)^2`; must be finite. Default 0.04.
    pub harris_k: f32,
}

impl Default for OrbParams {
    fn default() -> Self {
        Self {
            n_features: 500,
            scale_factor: 1.2,
            n_levels: 8,
            fast_threshold: 20,
            patch_size_px: 31,
            edge_threshold_px: 31,
            harris_k: 0.04,
        }
    }
}

/// A parameter outside its documented range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OrbParamsError {
    /// `scale_factor` is not a finite number above 1.
    #[error("scale_factor must be finite and above 1, got {0}")]
    ScaleFactor(f32),
    /// `n_levels` is 0 or above [`OrbParams::MAX_LEVELS`].
    #[error("n_levels must be 1..={max}, got {0}", max = OrbParams::MAX_LEVELS)]
    Levels(usize),
    /// `patch_size_px` is below 2 or above [`OrbParams::MAX_PATCH_SIZE_PX`].
    #[error("patch_size_px must be 2..={max}, got {0}", max = OrbParams::MAX_PATCH_SIZE_PX)]
    PatchSize(usize),
    /// `harris_k` is not finite.
    #[error("harris_k must be finite, got {0}")]
    HarrisK(f32),
}

impl OrbParams {
    /// Most pyramid levels accepted.
    pub const MAX_LEVELS: usize = 32;
    /// Largest patch accepted, pixels.
    pub const MAX_PATCH_SIZE_PX: usize = 127;

    /// Checks every field against its documented range (for configuration loaders; [`Orb::new`]
    /// replaces out-of-range fields by their defaults instead).
    pub fn validate(&self) -> Result<(), OrbParamsError> {
        if !(self.scale_factor.is_finite() && self.scale_factor > 1.0) {
            return Err(OrbParamsError::ScaleFactor(self.scale_factor));
        }
        if !(1..=Self::MAX_LEVELS).contains(&self.n_levels) {
            return Err(OrbParamsError::Levels(self.n_levels));
        }
        if !(2..=Self::MAX_PATCH_SIZE_PX).contains(&self.patch_size_px) {
            return Err(OrbParamsError::PatchSize(self.patch_size_px));
        }
        if !self.harris_k.is_finite() {
            return Err(OrbParamsError::HarrisK(self.harris_k));
        }
        Ok(())
    }

    /// These parameters with every out-of-range field replaced by its default.
    fn sanitised(&self) -> Self {
        let d = Self::default();
        let mut p = self.clone();
        if p.validate().is_err() {
            if !(p.scale_factor.is_finite() && p.scale_factor > 1.0) {
                p.scale_factor = d.scale_factor;
            }
            if !(1..=Self::MAX_LEVELS).contains(&p.n_levels) {
                p.n_levels = d.n_levels;
            }
            if !(2..=Self::MAX_PATCH_SIZE_PX).contains(&p.patch_size_px) {
                p.patch_size_px = d.patch_size_px;
            }
            if !p.harris_k.is_finite() {
                p.harris_k = d.harris_k;
            }
        }
        p
    }
}

/// A Harris-ranked candidate on one level.
#[derive(Debug, Clone, Copy)]
struct Candidate {
    x: usize,
    y: usize,
    response: f32,
}

/// The ORB extractor: parameters plus the reusable pyramid and scratch buffers.
#[derive(Debug, Clone)]
pub struct Orb {
    params: OrbParams,
    /// Keypoints per level, OpenCV's geometric split of `n_features`.
    quota_per_level: Vec<usize>,
    /// `scale_factor^level` per level.
    scale_per_level: Vec<f32>,
    /// The orientation disc.
    disc: Disc,
    brief: Brief,
    /// Distance from a level's border inside which no keypoint is kept, pixels.
    border_px: usize,
    level: Vec<u8>,
    next_level: Vec<u8>,
    smoothed: Vec<u8>,
    resize: ResizeScratch,
    blur: Blur,
    fast: FastScratch,
    corners: Vec<Corner>,
    histogram: Vec<usize>,
    candidates: Vec<Candidate>,
    found: Vec<(Keypoint, Descriptor)>,
}

impl Orb {
    /// An extractor for `params`; fields outside their documented ranges (see
    /// [`OrbParams::validate`]) are replaced by their defaults.
    pub fn new(params: OrbParams) -> Self {
        let params = params.sanitised();
        let n_levels = params.n_levels;
        let brief = Brief::new(params.patch_size_px);
        let half_patch = params.patch_size_px / 2;
        let border_px = params
            .edge_threshold_px
            .max(half_patch)
            .max(brief.reach_px)
            .max(HARRIS_REACH_PX)
            .max(CIRCLE_RADIUS_PX);
        // OpenCV's scale per level: (float) pow((double) scale_factor, level).
        let scale_per_level = (0..n_levels)
            .map(|l| f64::from(params.scale_factor).powi(l as i32) as f32)
            .collect();
        Self {
            quota_per_level: level_quotas(params.n_features, params.scale_factor, n_levels),
            scale_per_level,
            disc: Disc::new(half_patch),
            brief,
            border_px,
            params,
            level: Vec::new(),
            next_level: Vec::new(),
            smoothed: Vec::new(),
            resize: ResizeScratch::default(),
            blur: Blur::default(),
            fast: FastScratch::default(),
            corners: Vec::new(),
            histogram: vec![0; 256],
            candidates: Vec::new(),
            found: Vec::new(),
        }
    }

    /// The parameters in use (after out-of-range fields were replaced by defaults).
    pub fn params(&self) -> &OrbParams {
        &self.params
    }

    /// Detects keypoints in `image` and describes them. Clears and fills both vectors (same
    /// length, same order), strongest Harris response first; at most `n_features` entries.
    /// Never panics: images too small for a patch, flat images or empty images give none.
    pub fn detect_and_compute(
        &mut self,
        image: &GrayImage,
        keypoints: &mut Vec<Keypoint>,
        descriptors: &mut Vec<Descriptor>,
    ) {
        keypoints.clear();
        descriptors.clear();
        self.found.clear();
        let (w0, h0) = (image.width() as usize, image.height() as usize);
        let mut level = std::mem::take(&mut self.level);
        let mut next = std::mem::take(&mut self.next_level);
        let (mut w, mut h) = (w0, h0);
        // A level needs a pixel with the border all round it; levels only shrink, so the first
        // one without room ends the pyramid.
        let min_side_px = self.border_px.saturating_mul(2).saturating_add(1);
        for l in 0..self.params.n_levels {
            let scale = self.scale_per_level[l];
            if l > 0 {
                // OpenCV: cvRound(cols / scale) with a float division.
                let nw = (w0 as f32 / scale).round_ties_even() as usize;
                let nh = (h0 as f32 / scale).round_ties_even() as usize;
                if nw < min_side_px || nh < min_side_px {
                    break;
                }
                let src: &[u8] = if l == 1 { image.as_raw() } else { &level };
                pyramid::resize_bilinear(src, w, h, &mut next, nw, nh, &mut self.resize);
                std::mem::swap(&mut level, &mut next);
                (w, h) = (nw, nh);
            } else if w < min_side_px || h < min_side_px {
                break;
            }
            let img: &[u8] = if l == 0 { image.as_raw() } else { &level };
            self.process_level(img, w, h, l);
        }
        self.level = level;
        self.next_level = next;

        // Strongest first; ties broken by level and position so the order is reproducible.
        self.found.sort_unstable_by(|(a, _), (b, _)| {
            b.response
                .total_cmp(&a.response)
                .then(a.level.cmp(&b.level))
                .then(a.y_px.total_cmp(&b.y_px))
                .then(a.x_px.total_cmp(&b.x_px))
        });
        // Rounded per-level quotas can add up to a few more than asked for (OpenCV returns
        // them); keep the promise of at most n_features.
        self.found.truncate(self.params.n_features);
        keypoints.extend(self.found.iter().map(|(k, _)| *k));
        descriptors.extend(self.found.iter().map(|(_, d)| *d));
    }

    /// Detection, ranking, orientation and description on one level (`w` x `h`).
    fn process_level(&mut self, img: &[u8], w: usize, h: usize, level: usize) {
        let quota = self.quota_per_level[level];
        // Descriptor sample offsets are i32 within the pattern's window: a level wider than
        // about 2^31 / patch rows (tens of millions of pixels) is skipped rather than overflowed.
        let window_px = (2 * self.brief.reach_px + 1).saturating_mul(w + 1);
        if quota == 0 || window_px > i32::MAX as usize {
            return;
        }
        self.corners.clear();
        fast::detect(
            img,
            w,
            h,
            self.params.fast_threshold,
            self.border_px,
            &mut self.fast,
            &mut self.corners,
        );
        retain_best_scores_with_ties(
            &mut self.corners,
            quota.saturating_mul(2),
            &mut self.histogram,
        );

        self.candidates.clear();
        let k = self.params.harris_k;
        self.candidates
            .extend(self.corners.iter().map(|c| Candidate {
                x: c.x,
                y: c.y,
                response: describe::harris_response(img, w, c.x, c.y, k),
            }));
        let by_strength = |a: &Candidate, b: &Candidate| {
            b.response
                .total_cmp(&a.response)
                .then(a.y.cmp(&b.y))
                .then(a.x.cmp(&b.x))
        };
        if self.candidates.len() > quota {
            self.candidates
                .select_nth_unstable_by(quota - 1, by_strength);
            self.candidates.truncate(quota);
        }
        if self.candidates.is_empty() {
            return;
        }

        // Smooth only the pixels the descriptors can sample.
        let reach = self.brief.reach_px;
        let (mut rows, mut cols) = ((usize::MAX, 0), (usize::MAX, 0));
        for c in &self.candidates {
            rows = (rows.0.min(c.y - reach), rows.1.max(c.y + reach + 1));
            cols = (cols.0.min(c.x - reach), cols.1.max(c.x + reach + 1));
        }
        let region = pyramid::Region { rows, cols };
        pyramid::gaussian_blur(img, w, h, region, &mut self.smoothed, &mut self.blur);

        let scale = self.scale_per_level[level];
        for c in &self.candidates {
            let angle_rad = describe::centroid_angle_rad(img, w, c.x, c.y, &self.disc);
            let descriptor = self.brief.describe(&self.smoothed, w, c.x, c.y, angle_rad);
            let keypoint = Keypoint {
                x_px: c.x as f32 * scale,
                y_px: c.y as f32 * scale,
                level: level as u8,
                scale,
                angle_rad,
                response: c.response,
            };
            self.found.push((keypoint, descriptor));
        }
    }
}

/// OpenCV's split of `n_features` over `n_levels`: level `l` gets a share proportional to its
/// area, `n (1 - 1/s) / (1 - (1/s)^n_levels) * (1/s)^l` rounded, the last level the remainder.
fn level_quotas(n_features: usize, scale_factor: f32, n_levels: usize) -> Vec<usize> {
    let factor = (1.0 / f64::from(scale_factor)) as f32;
    let mut per_scale =
        n_features as f32 * (1.0 - factor) / (1.0 - f64::from(factor).powi(n_levels as i32) as f32);
    let mut quotas = Vec::with_capacity(n_levels);
    let mut sum = 0usize;
    for _ in 0..n_levels.saturating_sub(1) {
        let q = per_scale.round_ties_even().max(0.0) as usize;
        quotas.push(q);
        sum = sum.saturating_add(q);
        per_scale *= factor;
    }
    quotas.push(n_features.saturating_sub(sum));
    quotas
}

/// Keeps the `n` best corners by FAST score and every corner tied with the n-th, as OpenCV's
/// `KeyPointsFilter::retainBest`; raster order is kept. `histogram` is 256 counters of scratch.
fn retain_best_scores_with_ties(corners: &mut Vec<Corner>, n: usize, histogram: &mut [usize]) {
    if corners.len() <= n {
        return;
    }
    histogram.fill(0);
    for c in corners.iter() {
        histogram[usize::from(c.score)] += 1;
    }
    let mut kept = 0;
    let mut cut = 0u8;
    for score in (0..=255u8).rev() {
        kept += histogram[usize::from(score)];
        if kept >= n {
            cut = score;
            break;
        }
    }
    corners.retain(|c| c.score >= cut);
}

/// Hamming distance between two descriptors: the number of differing bits, 0 to 256.
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    a.chunks_exact(8)
        .zip(b.chunks_exact(8))
        .map(|(x, y)| {
            let x = u64::from_le_bytes(x.try_into().unwrap_or([0; 8]));
            let y = u64::from_le_bytes(y.try_into().unwrap_or([0; 8]));
            (x ^ y).count_ones()
        })
        .sum()
}

/// Synthetic images shared by the tests of this module and its parts.
#[cfg(test)]
pub(crate) mod test_images {
    use image::GrayImage;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// Smooth random texture: bilinear value noise with lattice spacing `cell_px`, values
    /// 40..215.
    pub fn value_noise(w: u32, h: u32, cell_px: f32, seed: u64) -> GrayImage {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let (gw, gh) = (
            (w as f32 / cell_px) as usize + 2,
            (h as f32 / cell_px) as usize + 2,
        );
        let lattice: Vec<f32> = (0..gw * gh)
            .map(|_| rng.random_range(40.0..215.0))
            .collect();
        GrayImage::from_fn(w, h, |x, y| {
            let (fx, fy) = (x as f32 / cell_px, y as f32 / cell_px);
            let (ix, iy) = (fx as usize, fy as usize);
            let (tx, ty) = (fx - ix as f32, fy - iy as f32);
            let at = |i: usize, j: usize| lattice[j * gw + i];
            let top = at(ix, iy) * (1.0 - tx) + at(ix + 1, iy) * tx;
            let bottom = at(ix, iy + 1) * (1.0 - tx) + at(ix + 1, iy + 1) * tx;
            image::Luma([(top * (1.0 - ty) + bottom * ty).round() as u8])
        })
    }

    /// `img` rotated by `angle_rad` about the pixel `(cx, cy)` (towards +y, as keypoint angles),
    /// bilinear; pixels from outside the source are `fill`.
    pub fn rotate(img: &GrayImage, angle_rad: f32, cx: f32, cy: f32, fill: u8) -> GrayImage {
        let (c, s) = (angle_rad.cos(), angle_rad.sin());
        let (w, h) = img.dimensions();
        GrayImage::from_fn(w, h, |x, y| {
            let (dx, dy) = (x as f32 - cx, y as f32 - cy);
            // Inverse rotation: where this output pixel comes from.
            let (sx, sy) = (cx + c * dx + s * dy, cy - s * dx + c * dy);
            image::Luma([sample_bilinear(img, sx, sy, fill)])
        })
    }

    /// Bilinear sample at `(x, y)` (pixel centres on integers); `fill` outside.
    pub fn sample_bilinear(img: &GrayImage, x: f32, y: f32, fill: u8) -> u8 {
        let (w, h) = img.dimensions();
        if x < 0.0 || y < 0.0 || x > (w - 1) as f32 || y > (h - 1) as f32 {
            return fill;
        }
        let (x0, y0) = (x.floor() as u32, y.floor() as u32);
        let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
        let (tx, ty) = (x - x0 as f32, y - y0 as f32);
        let p = |xx, yy| f32::from(img.get_pixel(xx, yy)[0]);
        let top = p(x0, y0) * (1.0 - tx) + p(x1, y0) * tx;
        let bottom = p(x0, y1) * (1.0 - tx) + p(x1, y1) * tx;
        (top * (1.0 - ty) + bottom * ty).round() as u8
    }

    /// A scene of random grey rectangles over a grey background, rendered at `scale` (image
    /// pixels per scene unit) with 4x4 supersampling, so the same scene can be seen at several
    /// scales without resampling an image.
    pub fn rectangles(w: u32, h: u32, scale: f32, seed: u64) -> GrayImage {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let rects: Vec<(f32, f32, f32, f32, f32)> = (0..60)
            .map(|_| {
                let (x, y) = (rng.random_range(0.0..160.0), rng.random_range(0.0..160.0));
                let (rw, rh) = (rng.random_range(6.0..30.0), rng.random_range(6.0..30.0));
                (x, y, x + rw, y + rh, rng.random_range(0.0..255.0))
            })
            .collect();
        let value_at = |u: f32, v: f32| {
            rects
                .iter()
                .rev()
                .find(|r| u >= r.0 && u < r.2 && v >= r.1 && v < r.3)
                .map_or(128.0, |r| r.4)
        };
        GrayImage::from_fn(w, h, |x, y| {
            let mut acc = 0.0;
            for k in 0..16 {
                let (sx, sy) = ((k % 4) as f32 + 0.5, (k / 4) as f32 + 0.5);
                acc += value_at((x as f32 + sx / 4.0) / scale, (y as f32 + sy / 4.0) / scale);
            }
            image::Luma([(acc / 16.0).round() as u8])
        })
    }
}

#[cfg(test)]
mod tests {
    use super::test_images::*;
    use super::*;

    fn run(orb: &mut Orb, img: &GrayImage) -> (Vec<Keypoint>, Vec<Descriptor>) {
        let (mut k, mut d) = (Vec::new(), Vec::new());
        orb.detect_and_compute(img, &mut k, &mut d);
        assert_eq!(k.len(), d.len());
        (k, d)
    }

    /// A white square on black with edges softened by a 3x3 box blur (as optics would).
    fn soft_square(size: u32, x0: u32, x1: u32) -> GrayImage {
        let inside = |x: i64, y: i64| {
            (x0 as i64..x1 as i64).contains(&x) && (x0 as i64..x1 as i64).contains(&y)
        };
        GrayImage::from_fn(size, size, |x, y| {
            let n = (-1..=1)
                .flat_map(|dy| (-1..=1).map(move |dx| (dx, dy)))
                .filter(|&(dx, dy)| inside(x as i64 + dx, y as i64 + dy))
                .count();
            image::Luma([(n * 255 / 9) as u8])
        })
    }

    #[test]
    fn defaults_are_opencvs() {
        let p = OrbParams::default();
        assert_eq!(
            (
                p.n_features,
                p.n_levels,
                p.fast_threshold,
                p.patch_size_px,
                p.edge_threshold_px
            ),
            (500, 8, 20, 31, 31)
        );
        assert_eq!((p.scale_factor, p.harris_k), (1.2, 0.04));
        assert_eq!(p.validate(), Ok(()));
    }

    #[test]
    fn features_are_split_over_levels_as_opencv_does() {
        let q = level_quotas(500, 1.2, 8);
        assert_eq!(q, vec![109, 90, 75, 63, 52, 44, 36, 31]);
        // Rounding up early levels can exceed the total (as in OpenCV); detect_and_compute then
        // keeps the strongest n_features.
        assert_eq!(level_quotas(7, 1.2, 8), vec![2, 1, 1, 1, 1, 1, 1, 0]);
        assert_eq!(level_quotas(0, 1.2, 3), vec![0, 0, 0]);
    }

    #[test]
    fn square_corners_are_found_once_each_at_full_resolution() {
        let img = soft_square(128, 44, 84);
        let (k, _) = run(&mut Orb::new(OrbParams::default()), &img);
        let corners = [(44.0, 44.0), (83.0, 44.0), (44.0, 83.0), (83.0, 83.0)];
        let level0: Vec<&Keypoint> = k.iter().filter(|k| k.level == 0).collect();
        assert_eq!(level0.len(), 4, "{level0:?}");
        for (cx, cy) in corners {
            let near = level0
                .iter()
                .filter(|k| (k.x_px - cx).abs() <= 1.0 && (k.y_px - cy).abs() <= 1.0)
                .count();
            assert_eq!(near, 1, "corner ({cx}, {cy}) in {level0:?}");
        }
        // Coarser levels see the same corners, within a level pixel or two.
        for kp in &k {
            let d = corners
                .iter()
                .map(|&(cx, cy)| (kp.x_px - cx).hypot(kp.y_px - cy))
                .fold(f32::MAX, f32::min);
            assert!(d <= 2.5 * kp.scale, "{kp:?} is {d} px from every corner");
        }
    }

    #[test]
    fn flat_images_have_no_keypoints() {
        let mut orb = Orb::new(OrbParams::default());
        for v in [0u8, 1, 128, 255] {
            let (k, d) = run(&mut orb, &GrayImage::from_pixel(320, 240, image::Luma([v])));
            assert!(k.is_empty() && d.is_empty(), "value {v}");
        }
    }

    #[test]
    fn count_is_capped_and_strongest_come_first() {
        let img = rectangles(320, 240, 2.0, 3);
        for n in [500, 50, 7, 1] {
            let params = OrbParams {
                n_features: n,
                ..OrbParams::default()
            };
            let (k, _) = run(&mut Orb::new(params), &img);
            assert!(!k.is_empty() && k.len() <= n, "n {n}: {}", k.len());
            assert!(k.windows(2).all(|p| p[0].response >= p[1].response));
            assert!(k
                .iter()
                .all(|k| k.response.is_finite()
                    && (0.0..std::f32::consts::TAU).contains(&k.angle_rad)));
        }
        let (k, _) = run(
            &mut Orb::new(OrbParams {
                n_features: 0,
                ..OrbParams::default()
            }),
            &img,
        );
        assert!(k.is_empty());
    }

    #[test]
    fn keypoints_keep_the_edge_threshold_and_report_their_level() {
        let img = rectangles(320, 240, 2.0, 4);
        let params = OrbParams::default();
        let (k, _) = run(&mut Orb::new(params.clone()), &img);
        assert!(k.iter().any(|k| k.level > 0));
        for kp in &k {
            let scale = params.scale_factor.powi(i32::from(kp.level));
            assert!((kp.scale - scale).abs() < 1e-4);
            let (lw, lh) = ((320.0 / scale).round(), (240.0 / scale).round());
            let (lx, ly) = (kp.x_px / scale, kp.y_px / scale);
            assert!(
                lx >= 31.0 - 1e-3 && ly >= 31.0 - 1e-3 && lx < lw - 31.0 && ly < lh - 31.0,
                "{kp:?}"
            );
        }
    }

    #[test]
    fn output_is_deterministic_and_independent_of_the_previous_frame() {
        let a = rectangles(320, 240, 2.0, 5);
        let b = value_noise(320, 240, 3.0, 6);
        let mut orb = Orb::new(OrbParams::default());
        let first = run(&mut orb, &a);
        let _ = run(&mut orb, &b);
        let _ = run(&mut orb, &GrayImage::new(7, 3));
        assert_eq!(run(&mut orb, &a), first);
        assert_eq!(run(&mut Orb::new(OrbParams::default()), &a), first);
    }

    #[test]
    fn bad_images_never_panic() {
        let mut orb = Orb::new(OrbParams::default());
        for (w, h) in [
            (0, 0),
            (1, 1),
            (10, 10),
            (62, 62),
            (63, 63),
            (0, 240),
            (320, 0),
            (5000, 1),
        ] {
            let (k, _) = run(&mut orb, &rectangles(w, h, 1.0, 7));
            assert!(k.is_empty(), "{w}x{h}");
        }
        let (k, _) = run(
            &mut orb,
            &GrayImage::from_pixel(4000, 3000, image::Luma([255])),
        );
        assert!(k.is_empty());
        let (k, _) = run(&mut orb, &GrayImage::new(321, 241));
        assert!(k.is_empty());
        // Odd sizes with texture work at every level.
        for (w, h) in [(321, 241), (100, 333), (64, 63)] {
            let (k, _) = run(&mut orb, &rectangles(w, h, 2.0, 8));
            assert!(
                k.iter().all(|k| k.x_px < w as f32 && k.y_px < h as f32),
                "{w}x{h}"
            );
        }
    }

    #[test]
    fn out_of_range_parameters_are_reported_and_replaced() {
        let bad = OrbParams {
            n_features: usize::MAX,
            scale_factor: f32::NAN,
            n_levels: 0,
            fast_threshold: 0,
            patch_size_px: 0,
            edge_threshold_px: 0,
            harris_k: f32::INFINITY,
        };
        assert!(matches!(bad.validate(), Err(OrbParamsError::ScaleFactor(v)) if v.is_nan()));
        assert!(matches!(
            OrbParams {
                scale_factor: 1.0,
                ..OrbParams::default()
            }
            .validate(),
            Err(OrbParamsError::ScaleFactor(_))
        ));
        assert!(matches!(
            OrbParams {
                n_levels: 33,
                ..OrbParams::default()
            }
            .validate(),
            Err(OrbParamsError::Levels(33))
        ));
        assert!(matches!(
            OrbParams {
                patch_size_px: 1,
                ..OrbParams::default()
            }
            .validate(),
            Err(OrbParamsError::PatchSize(1))
        ));
        assert!(matches!(
            OrbParams {
                harris_k: f32::NAN,
                ..OrbParams::default()
            }
            .validate(),
            Err(OrbParamsError::HarrisK(_))
        ));
        let mut orb = Orb::new(bad);
        assert_eq!(orb.params().n_levels, 8);
        assert_eq!(orb.params().patch_size_px, 31);
        let img = rectangles(200, 150, 2.0, 9);
        let (k, _) = run(&mut orb, &img);
        assert!(!k.is_empty());
        // Extreme but valid values.
        for params in [
            OrbParams {
                edge_threshold_px: usize::MAX,
                ..OrbParams::default()
            },
            OrbParams {
                edge_threshold_px: 0,
                patch_size_px: 2,
                ..OrbParams::default()
            },
            OrbParams {
                scale_factor: 1.0001,
                n_levels: 32,
                ..OrbParams::default()
            },
            OrbParams {
                scale_factor: 1e30,
                ..OrbParams::default()
            },
            OrbParams {
                fast_threshold: 255,
                ..OrbParams::default()
            },
            OrbParams {
                patch_size_px: 127,
                ..OrbParams::default()
            },
        ] {
            let _ = run(&mut Orb::new(params), &img);
        }
    }

    #[test]
    fn other_patch_sizes_use_the_seeded_pattern() {
        let img = rectangles(240, 240, 2.0, 10);
        let params = OrbParams {
            patch_size_px: 21,
            edge_threshold_px: 21,
            ..OrbParams::default()
        };
        let (k, d) = run(&mut Orb::new(params.clone()), &img);
        assert!(!k.is_empty());
        assert_eq!(run(&mut Orb::new(params), &img), (k, d));
    }

    #[test]
    fn descriptors_survive_rotation_and_tell_patches_apart() {
        let size = 97;
        let c = (size / 2) as usize;
        let texture = value_noise(size, size, 4.0, 11);
        let other = value_noise(size, size, 4.0, 12);
        let describe_centre = |img: &GrayImage| -> Descriptor {
            let (w, h) = (size as usize, size as usize);
            let mut smoothed = Vec::new();
            let region = pyramid::Region {
                rows: (0, h),
                cols: (0, w),
            };
            pyramid::gaussian_blur(
                img.as_raw(),
                w,
                h,
                region,
                &mut smoothed,
                &mut pyramid::Blur::default(),
            );
            let angle = describe::centroid_angle_rad(img.as_raw(), w, c, c, &Disc::new(15));
            Brief::new(31).describe(&smoothed, w, c, c, angle)
        };
        let reference = describe_centre(&texture);
        for degrees in [30.0f32, 90.0, 145.0] {
            let rotated = rotate(&texture, degrees.to_radians(), c as f32, c as f32, 128);
            let d = hamming(&reference, &describe_centre(&rotated));
            assert!(d < 64, "{degrees}°: {d} bits differ");
        }
        let d = hamming(&reference, &describe_centre(&other));
        assert!(d > 90, "unrelated patches: only {d} bits differ");
    }

    #[test]
    fn a_scaled_scene_matches_across_levels() {
        let near = rectangles(180, 180, 1.0, 13);
        let far = rectangles(270, 270, 1.5, 13);
        let mut orb = Orb::new(OrbParams::default());
        let (ka, da) = run(&mut orb, &near);
        let (kb, db) = run(&mut orb, &far);
        let mut matched = 0;
        let mut considered = 0;
        for (a, d) in ka.iter().zip(&da) {
            let (bx, by) = (a.x_px * 1.5, a.y_px * 1.5);
            let best = kb
                .iter()
                .zip(&db)
                .filter(|(b, _)| {
                    b.level > a.level && (b.x_px - bx).hypot(b.y_px - by) <= 2.0 * b.scale
                })
                .map(|(_, e)| hamming(d, e))
                .min();
            if let Some(bits) = best {
                considered += 1;
                matched += usize::from(bits < 64);
            }
        }
        assert!(
            considered >= 10 && matched * 2 >= considered,
            "{matched} of {considered} matched"
        );
    }

    #[test]
    fn hamming_counts_differing_bits() {
        let a = [0u8; 32];
        let mut b = [0u8; 32];
        assert_eq!(hamming(&a, &b), 0);
        b[0] = 0b1011;
        b[31] = 0x80;
        assert_eq!(hamming(&a, &b), 4);
        assert_eq!(hamming(&[0xff; 32], &a), 256);
    }
}
