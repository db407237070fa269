//! The marker template: the marker image's ORB features at every scale and tilt the detector
//! searches, grouped by view.

use std::path::Path;

use image::{imageops, GrayImage, Luma};
use nalgebra::{Matrix3, Rotation3, Unit, Vector3};

use crate::error::LvsError;
use crate::homography::{Homography, Point};
use crate::orb::{Descriptor, Keypoint, Orb, OrbParams};

/// How the marker template is built. `Default` is tuned for 320x240 frames of a 120° camera
/// 0.2-3.6 m above the marker.
#[derive(Clone, Debug, PartialEq)]
pub struct TemplateParams {
    /// Sides at which the marker is rendered and described, pixels. Small markers are seen
    /// only on the frame's pyramid level 0, so the sides step by ORB's own 1.2 (a coarser 1.5
    /// step found a third as many 40 px markers); the smallest bounds the farthest range (a
    /// 24 px template matches markers from about 30 px), the largest the closest (a 372 px
    /// template covers a marker filling a 320x240 frame). Default 24, 29, ... 372 (16 sides).
    pub render_sides_px: Vec<u32>,
    /// Border of `margin_grey` around each rendering so that features at the marker's edge are
    /// inside ORB's edge threshold, pixels. Default 40 (> ORB's 31 px edge threshold).
    pub margin_px: u32,
    /// Grey level of that border, standing in for the plate around the marker. Default 96.
    pub margin_grey: u8,
    /// Besides the straight view, each size is also rendered tilted by each of these angles
    /// towards each of the four marker sides, degrees. ORB's descriptors are not perspective
    /// invariant, and a 20° camera tilt with the marker near the edge of a 120° image squashes
    /// it up to 2:1 (the line of sight meets the plate at up to 75°). Default [45]: at 20° tilt
    /// (50 frames each) 40 px markers are found 82 % of the time instead of 62 %, 60 px 98 %
    /// instead of 80 %, 100 px 100 % instead of 90 %; it triples the template and so the
    /// matching time (hence `view_max_side_px`).
    pub view_tilts_deg: Vec<f64>,
    /// Tilted views are rendered only for sizes up to this, pixels: larger markers are near
    /// and seen over enough corners straight on; views cost matching time. Default 128.
    pub view_max_side_px: u32,
    /// ORB settings for each rendering. Default: OpenCV's, but one pyramid level (the renderings
    /// are the scales) and up to 1000 features (every marker corner at the large sizes).
    pub orb: OrbParams,
}

impl Default for TemplateParams {
    fn default() -> Self {
        Self {
            render_sides_px: vec![
                24, 29, 35, 41, 50, 60, 72, 86, 104, 124, 149, 179, 215, 258, 310, 372,
            ],
            margin_px: 40,
            margin_grey: 96,
            view_tilts_deg: vec![45.0],
            view_max_side_px: 128,
            orb: OrbParams {
                n_features: 1000,
                n_levels: 1,
                ..OrbParams::default()
            },
        }
    }
}

/// Fewest distinct marker points with ORB features for a usable template (a blank square has
/// only its corners, seen slightly apart in the tilted views; the shipped marker has hundreds).
const MIN_TEMPLATE_POINTS: usize = 32;
/// Smallest accepted marker image side, pixels.
const MIN_MARKER_SIDE_PX: u32 = 16;

/// The marker as the detector knows it: ORB keypoints and descriptors of the marker rendered at
/// several sizes, with each keypoint's position in marker-image pixels and the group of
/// keypoints that describe the same physical point at different sizes.
#[derive(Clone, Debug)]
pub struct MarkerTemplate {
    /// Every descriptor of every rendering: what acquisition ([`MarkerDetector::detect`])
    /// matches against.
    pub(super) all: DescriptorSet,
    /// The straight (untilted) views alone: what tracking ([`MarkerDetector::track`]) matches
    /// against, a few sizes at a time.
    pub(super) straight: DescriptorSet,
    /// Marker-image side, pixels.
    pub(super) side_px: f64,
    /// Physical marker side, metres.
    pub(super) side_m: f64,
}

/// Template descriptors with their marker positions and groups, stored size by size (smallest
/// rendering first), so that the descriptors of neighbouring sizes form one contiguous slice.
#[derive(Clone, Debug, Default)]
pub(super) struct DescriptorSet {
    /// Keypoint positions in marker-image pixels, one per descriptor.
    pub(super) positions_px: Vec<Point>,
    /// ORB descriptors, one per position.
    pub(super) descriptors: Vec<Descriptor>,
    /// Group of each descriptor (same physical point at other renderings), for the ratio test.
    pub(super) groups: Vec<u32>,
    /// The rendered sides in increasing order, each with the range of its descriptors.
    pub(super) sizes: Vec<TemplateSize>,
}

/// The descriptors of one rendered side of the template.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) struct TemplateSize {
    /// Side of the marker in this rendering, pixels.
    pub(super) side_px: u32,
    /// First descriptor of this side.
    pub(super) start: usize,
    /// One past its last descriptor.
    pub(super) end: usize,
}

impl DescriptorSet {
    /// The features for which `keep(feature index)` holds, in order, with their groups; `sizes`
    /// gives each rendered side's range of feature indices.
    fn from_features(
        features: &[(Point, Descriptor, f64)],
        groups: &[u32],
        sizes: &[TemplateSize],
        keep: impl Fn(usize) -> bool,
    ) -> Self {
        let mut set = Self::default();
        for s in sizes {
            let start = set.descriptors.len();
            for i in (s.start..s.end).filter(|&i| keep(i)) {
                set.positions_px.push(features[i].0);
                set.descriptors.push(features[i].1);
                set.groups.push(groups[i]);
            }
            set.sizes.push(TemplateSize {
                side_px: s.side_px,
                start,
                end: set.descriptors.len(),
            });
        }
        set
    }

    /// The descriptors of the rendered sides within `[lo_px, hi_px]`, as one index range. If no
    /// side is in the interval, the side nearest to it (by ratio) alone. No allocation.
    pub(super) fn sizes_between(&self, lo_px: f64, hi_px: f64) -> std::ops::Range<usize> {
        let inside = |s: &&TemplateSize| (lo_px..=hi_px).contains(&f64::from(s.side_px));
        let first = self.sizes.iter().find(inside);
        let last = self.sizes.iter().rev().find(inside);
        if let (Some(a), Some(b)) = (first, last) {
            return a.start..b.end;
        }
        let distance = |s: &TemplateSize| {
            let side = f64::from(s.side_px);
            (side / hi_px).max(lo_px / side)
        };
        self.sizes
            .iter()
            .min_by(|a, b| distance(a).total_cmp(&distance(b)))
            .map_or(0..0, |s| s.start..s.end)
    }
}

impl MarkerTemplate {
    /// Builds the template from a square marker image (e.g. [`crate::marker::generate`]) with
    /// the default [`TemplateParams`]. `side_m` is the printed side, metres.
    pub fn from_image(marker: &GrayImage, side_m: f64) -> Result<Self, LvsError> {
        Self::from_image_with(marker, side_m, &TemplateParams::default())
    }

    /// Builds the template with explicit settings.
    pub fn from_image_with(
        marker: &GrayImage,
        side_m: f64,
        params: &TemplateParams,
    ) -> Result<Self, LvsError> {
        let (w, h) = marker.dimensions();
        if w != h {
            return Err(LvsError::MarkerNotSquare {
                width_px: w,
                height_px: h,
            });
        }
        if w < MIN_MARKER_SIDE_PX {
            return Err(LvsError::MarkerTooSmall {
                side_px: w,
                min_px: MIN_MARKER_SIDE_PX,
            });
        }
        if !(side_m.is_finite() && side_m > 0.0) {
            return Err(LvsError::MarkerSide(side_m));
        }
        if params
            .render_sides_px
            .iter()
            .any(|&s| !(8..=4096).contains(&s))
            || params.render_sides_px.is_empty()
        {
            return Err(LvsError::TemplateParams(format!(
                "render_sides_px {:?}: need at least one side, each 8 to 4096 px",
                params.render_sides_px
            )));
        }
        if params.margin_px > 1024 {
            return Err(LvsError::TemplateParams(format!(
                "margin_px {}: at most 1024 px",
                params.margin_px
            )));
        }
        if !params
            .view_tilts_deg
            .iter()
            .all(|t| t.is_finite() && t.abs() < 80.0)
        {
            return Err(LvsError::TemplateParams(format!(
                "view_tilts_deg {:?}: each must be finite and under 80°",
                params.view_tilts_deg
            )));
        }
        let side_px = f64::from(w);
        let mut orb = Orb::new(params.orb.clone());
        let mut keypoints: Vec<Keypoint> = Vec::new();
        let mut found: Vec<Descriptor> = Vec::new();
        // (position, descriptor, marker-image pixels per rendering pixel)
        let mut features: Vec<(Point, Descriptor, f64)> = Vec::new();
        let mut views = vec![(0.0, 0.0)];
        for &tilt in &params.view_tilts_deg {
            views.extend([0.0, 90.0, 180.0, 270.0].map(|axis| (tilt, axis)));
        }
        let mut render_sides = params.render_sides_px.clone();
        render_sides.sort_unstable();
        render_sides.dedup();
        let mut sizes = Vec::with_capacity(render_sides.len());
        // Whether each feature comes from the straight view.
        let mut straight: Vec<bool> = Vec::new();
        for &render_px in &render_sides {
            let start = features.len();
            let scaled =
                imageops::resize(marker, render_px, render_px, imageops::FilterType::Triangle);
            let to_marker = side_px / f64::from(render_px);
            let n_views = if render_px <= params.view_max_side_px {
                views.len()
            } else {
                1
            };
            for (view, &(tilt_deg, axis_deg)) in views[..n_views].iter().enumerate() {
                let Some((canvas, to_scaled)) = render_view(&scaled, tilt_deg, axis_deg, params)
                else {
                    continue;
                };
                orb.detect_and_compute(&canvas, &mut keypoints, &mut found);
                for (k, d) in keypoints.iter().zip(&found) {
                    let Some([sx, sy]) = to_scaled.apply([f64::from(k.x_px), f64::from(k.y_px)])
                    else {
                        continue;
                    };
                    // Pixel centre m of the scaled marker is c of the original: m + 0.5 = (c + 0.5) s / W.
                    let (x, y) = ((sx + 0.5) * to_marker - 0.5, (sy + 0.5) * to_marker - 0.5);
                    let inside =
                        (-0.5..side_px - 0.5).contains(&x) && (-0.5..side_px - 0.5).contains(&y);
                    if inside {
                        features.push(([x, y], *d, to_marker * f64::from(k.scale)));
                        straight.push(view == 0);
                    }
                }
            }
            sizes.push(TemplateSize {
                side_px: render_px,
                start,
                end: features.len(),
            });
        }
        let groups = group_same_points(&features);
        let points = groups.iter().max().map_or(0, |g| *g as usize + 1);
        if points < MIN_TEMPLATE_POINTS {
            return Err(LvsError::MarkerFeatureless {
                found: points,
                needed: MIN_TEMPLATE_POINTS,
            });
        }
        Ok(Self {
            all: DescriptorSet::from_features(&features, &groups, &sizes, |_| true),
            straight: DescriptorSet::from_features(&features, &groups, &sizes, |i| straight[i]),
            side_px,
            side_m,
        })
    }

    /// Reads a PNG or JPEG marker image and builds the template (the crate's only file access).
    pub fn load(path: &Path, side_m: f64) -> Result<Self, LvsError> {
        let bytes = std::fs::read(path).map_err(|source| LvsError::MarkerRead {
            path: path.to_owned(),
            source,
        })?;
        let image = image::load_from_memory(&bytes).map_err(|source| LvsError::MarkerDecode {
            path: path.to_owned(),
            source,
        })?;
        Self::from_image(&image.into_luma8(), side_m)
    }

    /// The marker's corners in marker-image pixels: top-left, top-right, bottom-right,
    /// bottom-left (clockwise on screen).
    pub fn corners_px(&self) -> [Point; 4] {
        let (a, b) = (-0.5, self.side_px - 0.5);
        [[a, a], [b, a], [b, b], [a, b]]
    }

    /// The marker's centre in marker-image pixels.
    pub fn center_px(&self) -> Point {
        let c = self.side_px / 2.0 - 0.5;
        [c, c]
    }

    /// Physical side of the marker, metres.
    pub fn side_m(&self) -> f64 {
        self.side_m
    }

    /// Number of template features (over all renderings).
    pub fn len(&self) -> usize {
        self.all.descriptors.len()
    }

    /// Whether the template has no features (never true for a built template).
    pub fn is_empty(&self) -> bool {
        self.all.descriptors.is_empty()
    }
}

/// One template view: the scaled marker seen tilted by `tilt_deg` about an in-plane axis at
/// `axis_deg` (a pinhole at 1.5 marker sides, the centre's scale kept), on a `margin_px` border of
/// `margin_grey`, bilinear. Returns the canvas and its map back to scaled-marker pixels.
fn render_view(
    scaled: &GrayImage,
    tilt_deg: f64,
    axis_deg: f64,
    params: &TemplateParams,
) -> Option<(GrayImage, Homography)> {
    let s = f64::from(scaled.width());
    let c = (s - 1.0) / 2.0;
    let depth = 1.5 * s;
    let axis = Unit::new_normalize(Vector3::new(
        axis_deg.to_radians().cos(),
        axis_deg.to_radians().sin(),
        0.0,
    ));
    let r = Rotation3::from_axis_angle(&axis, tilt_deg.to_radians());
    let rm = r.matrix();
    let k = Matrix3::new(depth, 0.0, 0.0, 0.0, depth, 0.0, 0.0, 0.0, 1.0);
    let pose = Matrix3::from_columns(&[
        rm.column(0).into(),
        rm.column(1).into(),
        Vector3::new(0.0, 0.0, depth),
    ]);
    let centre = Matrix3::new(1.0, 0.0, -c, 0.0, 1.0, -c, 0.0, 0.0, 1.0);
    let view = Homography::from_matrix(k * pose * centre)?;
    let corners = [
        [-0.5, -0.5],
        [s - 0.5, -0.5],
        [s - 0.5, s - 0.5],
        [-0.5, s - 0.5],
    ];
    let projected = corners.map(|p| view.apply(p));
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for p in projected {
        let p = p?;
        for a in 0..2 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let margin = f64::from(params.margin_px);
    let shift = Matrix3::new(
        1.0,
        0.0,
        margin - lo[0] - 0.5,
        0.0,
        1.0,
        margin - lo[1] - 0.5,
        0.0,
        0.0,
        1.0,
    );
    let to_canvas = Homography::from_matrix(shift * view.matrix())?;
    let to_scaled = to_canvas.inverse()?;
    let cw = (hi[0] - lo[0] + 2.0 * margin).ceil() as u32;
    let ch = (hi[1] - lo[1] + 2.0 * margin).ceil() as u32;
    let grey = f64::from(params.margin_grey);
    let canvas = GrayImage::from_fn(cw, ch, |x, y| {
        let v = to_scaled
            .apply([f64::from(x), f64::from(y)])
            .filter(|m| (-0.5..s - 0.5).contains(&m[0]) && (-0.5..s - 0.5).contains(&m[1]))
            .map_or(grey, |m| bilinear(scaled, m));
        Luma([v.round().clamp(0.0, 255.0) as u8])
    });
    Some((canvas, to_scaled))
}

/// Bilinear sample at a pixel-centre position, edges clamped.
pub(super) fn bilinear(img: &GrayImage, p: Point) -> f64 {
    let (w, h) = (i64::from(img.width()), i64::from(img.height()));
    let (x0, y0) = (p[0].floor(), p[1].floor());
    let (fx, fy) = (p[0] - x0, p[1] - y0);
    let at = |x: i64, y: i64| {
        f64::from(
            img.get_pixel(x.clamp(0, w - 1) as u32, y.clamp(0, h - 1) as u32)
                .0[0],
        )
    };
    let (x0, y0) = (x0 as i64, y0 as i64);
    let top = at(x0, y0) * (1.0 - fx) + at(x0 + 1, y0) * fx;
    let bottom = at(x0, y0 + 1) * (1.0 - fx) + at(x0 + 1, y0 + 1) * fx;
    top * (1.0 - fy) + bottom * fy
}

/// Greedy grouping of features that are the same marker point at different renderings: finest
/// renderings first, each feature joins the nearest existing group leader within 1.5 of its own
/// rendering pixels (in marker pixels), else leads a new group. Non-transitive, so groups stay
/// small.
fn group_same_points(features: &[(Point, Descriptor, f64)]) -> Vec<u32> {
    let mut order: Vec<usize> = (0..features.len()).collect();
    order.sort_by(|&a, &b| features[a].2.total_cmp(&features[b].2).then(a.cmp(&b)));
    let mut leaders: Vec<Point> = Vec::new();
    let mut groups = vec![0u32; features.len()];
    for i in order {
        let (p, _, px_size) = features[i];
        let radius_sq = (1.5 * px_size).powi(2);
        let nearest = leaders
            .iter()
            .enumerate()
            .map(|(g, l)| (g, (l[0] - p[0]).powi(2) + (l[1] - p[1]).powi(2)))
            .filter(|&(_, d)| d <= radius_sq)
            .min_by(|a, b| a.1.total_cmp(&b.1));
        groups[i] = match nearest {
            Some((g, _)) => g as u32,
            None => {
                leaders.push(p);
                (leaders.len() - 1) as u32
            }
        };
    }
    groups
}
