//! Where in a frame the marker may be, found cheaply before any ORB: the marker is a dense
//! pattern of black and white blocks, so a window that holds it is full of strong edges while
//! the ring of frame around it (the grey plate, the UGV's body, the ground) has fewer. Each
//! window side of a geometric series is slid over the frame and scored by its edge density
//! minus that of the ring around it (a blob detector on the edge map, like a difference of
//! boxes); the best-scoring windows that do not overlap are the candidates, each with its side
//! as the marker's estimated size. The detector then searches only those regions, resampled so
//! that ORB sees the marker at a size it describes well.
//!
//! Cost: one pass over the frame (and its halves) for the edge map and its integral image,
//! then a few constant-time box sums per window: about 0.8 ms of a 640x480 acquisition on one
//! core (a `perf` profile of acquisitions on rendered frames without the marker).

/// How candidates are found. `Default` was chosen on rendered frames (the `lvs_resolution`
/// benchmark of `sitl`).
#[derive(Clone, Debug, PartialEq)]
pub struct CandidateParams {
    /// A pixel is an edge pixel when `|I(x+1, y) - I(x, y)| + |I(x, y+1) - I(x, y)|` reaches this,
    /// grey levels. Default 60: the marker's black-white steps are well above, most ground texture
    /// below.
    pub edge_threshold: u16,
    /// Smallest window side searched, frame pixels. Default 16.
    pub min_side_px: f64,
    /// Windows from this side to twice it are scored on the frame, wider ones on the frame
    /// halved as often as brings them into that range (2x2 means), pixels. Default 32.
    pub level_side_px: f64,
    /// Ratio between consecutive window sides. Default 1.25.
    pub side_step: f64,
    /// Windows are placed every `stride_fraction` x side, pixels (at least 2). Default 0.25.
    pub stride_fraction: f64,
    /// The ring around a window of side s reaches `ring_fraction` x s beyond it on each side.
    /// Default 0.25.
    pub ring_fraction: f64,
    /// Least accepted score (window edge density minus ring edge density, 0 to 1). Default 0.1.
    pub min_score: f64,
    /// Least edge density inside an accepted window. Default 0.2.
    pub min_density: f64,
    /// Most candidates returned, best first. Default 3: on 200 rendered 640x480 views the
    /// marker was the best candidate whenever it was missed, and 3 instead of 6 found the same
    /// markers with the acquisition p99 at 21 instead of 33 ms (the frames without the marker
    /// search every candidate).
    pub max_candidates: usize,
}

impl Default for CandidateParams {
    fn default() -> Self {
        Self {
            edge_threshold: 60,
            min_side_px: 16.0,
            level_side_px: 32.0,
            side_step: 1.25,
            stride_fraction: 0.25,
            ring_fraction: 0.25,
            min_score: 0.1,
            min_density: 0.2,
            max_candidates: 3,
        }
    }
}

/// A region that may hold the marker: an axis-aligned square window.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Candidate {
    /// Window centre, frame pixels (pixel centres on integers).
    pub center_px: [f64; 2],
    /// Window side, frame pixels: the marker's estimated side.
    pub side_px: f64,
    /// Edge density in the window minus that in the ring around it.
    pub score: f64,
}

/// Finds candidates; owns its buffers (no allocation once warm for a frame size).
#[derive(Clone, Debug, Default)]
pub(super) struct CandidateFinder {
    /// The frame halved (2x2 means) once per level above 0, level 1 first; the first `built`
    /// are the current frame's.
    halves: Vec<Level>,
    built: usize,
    /// Integral image of the edge map of the level being searched, `(w + 1) x (h + 1)`.
    integral: Vec<u32>,
    /// One row's edge flags.
    edges: Vec<u8>,
    /// Every window that passed the thresholds, before suppression.
    scored: Vec<Candidate>,
}

/// One halved copy of the frame.
#[derive(Clone, Debug, Default)]
struct Level {
    pixels: Vec<u8>,
    width: usize,
    height: usize,
}

impl CandidateFinder {
    /// The candidates in the row-major `w` x `h` frame `pixels`, best first, into `out`.
    ///
    /// Edges are counted on the level of a 2x2-mean pyramid where the window is
    /// `level_side_px` to twice that wide: the marker's blocks are a few pixels wide there at
    /// any distance, so its edge density does not fall as it comes nearer.
    pub(super) fn find(
        &mut self,
        pixels: &[u8],
        w: usize,
        h: usize,
        params: &CandidateParams,
        out: &mut Vec<Candidate>,
    ) {
        out.clear();
        self.scored.clear();
        self.built = 0;
        if w < 2 || h < 2 || pixels.len() < w * h {
            return;
        }
        let step = params.side_step.max(1.05);
        let max_side = w.min(h) as f64;
        let level_side = params.level_side_px.max(4.0);
        let mut side = params.min_side_px.max(4.0);
        let mut searched_level = usize::MAX;
        while side <= max_side {
            let level = (side / level_side).log2().floor().max(0.0) as usize;
            if level != searched_level {
                self.build_halves(pixels, w, h, level);
                let (src, lw, lh) = match level {
                    0 => (pixels, w, h),
                    l => {
                        let l = &self.halves[l - 1];
                        (&l.pixels[..], l.width, l.height)
                    }
                };
                if lw < 2 || lh < 2 {
                    break;
                }
                edge_integral(
                    src,
                    lw,
                    lh,
                    params.edge_threshold,
                    &mut self.integral,
                    &mut self.edges,
                );
                searched_level = level;
            }
            let (lw, lh) = match level {
                0 => (w, h),
                l => (self.halves[l - 1].width, self.halves[l - 1].height),
            };
            score_windows(
                &self.integral,
                lw,
                lh,
                side / f64::from(1u32 << level),
                level,
                params,
                &mut self.scored,
            );
            side *= step;
        }
        // Best first (ties: smaller window, then position, so the order is total), then greedy
        // suppression of windows whose centre lies inside an accepted one.
        self.scored.sort_by(|a, b| {
            b.score
                .total_cmp(&a.score)
                .then(a.side_px.total_cmp(&b.side_px))
                .then(a.center_px[1].total_cmp(&b.center_px[1]))
                .then(a.center_px[0].total_cmp(&b.center_px[0]))
        });
        for c in &self.scored {
            if out.len() >= params.max_candidates {
                break;
            }
            let overlaps = out.iter().any(|o| {
                let reach = 0.5 * o.side_px.max(c.side_px);
                (o.center_px[0] - c.center_px[0]).abs() < reach
                    && (o.center_px[1] - c.center_px[1]).abs() < reach
            });
            if !overlaps {
                out.push(*c);
            }
        }
    }

    /// Halves the frame until `level` exists (level l is `halves[l - 1]`).
    fn build_halves(&mut self, pixels: &[u8], w: usize, h: usize, level: usize) {
        while self.built < level {
            if self.halves.len() == self.built {
                self.halves.push(Level::default());
            }
            let (done, rest) = self.halves.split_at_mut(self.built);
            let (src, sw, sh) = match done.last() {
                Some(l) => (&l.pixels[..], l.width, l.height),
                None => (pixels, w, h),
            };
            let half = &mut rest[0];
            (half.width, half.height) = (sw / 2, sh / 2);
            half.pixels.clear();
            for y in 0..sh / 2 {
                let (a, b) = (&src[2 * y * sw..][..sw], &src[(2 * y + 1) * sw..][..sw]);
                half.pixels.extend((0..sw / 2).map(|x| {
                    let sum = u16::from(a[2 * x])
                        + u16::from(a[2 * x + 1])
                        + u16::from(b[2 * x])
                        + u16::from(b[2 * x + 1]);
                    ((sum + 2) / 4) as u8
                }));
            }
            self.built += 1;
        }
    }
}

/// Scores every window of `side` level pixels on pyramid `level` (whose edge integral is
/// `integral`, the level `w` x `h`), pushing those that pass the thresholds, in frame pixels.
fn score_windows(
    integral: &[u32],
    w: usize,
    h: usize,
    side: f64,
    level: usize,
    params: &CandidateParams,
    scored: &mut Vec<Candidate>,
) {
    let stride = w + 1;
    // Edge pixels in columns x0..x1, rows y0..y1 (clipped to the level), and the area.
    let sum = |x0: i64, y0: i64, x1: i64, y1: i64| -> (u32, u32) {
        let cx = |x: i64| x.clamp(0, w as i64) as usize;
        let cy = |y: i64| y.clamp(0, h as i64) as usize;
        let (x0, x1, y0, y1) = (cx(x0), cx(x1), cy(y0), cy(y1));
        let at = |x: usize, y: usize| integral[y * stride + x];
        let s = at(x1, y1) + at(x0, y0) - at(x1, y0) - at(x0, y1);
        (s, ((x1 - x0) * (y1 - y0)) as u32)
    };
    let s = side.round().max(2.0) as usize;
    if s > w || s > h {
        return;
    }
    let ring = (params.ring_fraction * side).round().max(1.0) as i64;
    let pitch = ((params.stride_fraction * side).round() as usize).max(1);
    // Level pixel i covers frame pixels i 2^l .. (i + 1) 2^l.
    let to_frame = f64::from(1u32 << level);
    for y0 in (0..=h - s).step_by(pitch) {
        for x0 in (0..=w - s).step_by(pitch) {
            let (x, y, n) = (x0 as i64, y0 as i64, s as i64);
            let (inside, area) = sum(x, y, x + n, y + n);
            let density = f64::from(inside) / f64::from(area);
            if density < params.min_density {
                continue;
            }
            let (outer, outer_area) = sum(x - ring, y - ring, x + n + ring, y + n + ring);
            let ring_area = outer_area - area;
            let ring_density = if ring_area == 0 {
                0.0
            } else {
                f64::from(outer - inside) / f64::from(ring_area)
            };
            let score = density - ring_density;
            if score >= params.min_score {
                // Frame columns x0 2^l .. (x0 + s) 2^l have centres up to one less.
                scored.push(Candidate {
                    center_px: [
                        (x0 as f64 + s as f64 / 2.0) * to_frame - 0.5,
                        (y0 as f64 + s as f64 / 2.0) * to_frame - 0.5,
                    ],
                    side_px: s as f64 * to_frame,
                    score,
                });
            }
        }
    }
}

/// The integral image of the edge map of the row-major `w` x `h` `pixels` into `integral`
/// (`(w + 1) x (h + 1)`; see [`CandidateParams::edge_threshold`]); the last column and row,
/// which have no forward neighbour, are never edges.
fn edge_integral(
    pixels: &[u8],
    w: usize,
    h: usize,
    threshold: u16,
    integral: &mut Vec<u32>,
    edges: &mut Vec<u8>,
) {
    let stride = w + 1;
    integral.clear();
    integral.resize(stride * (h + 1), 0);
    for y in 0..h {
        let (done, rest) = integral.split_at_mut((y + 1) * stride);
        let above = &done[y * stride..];
        let current = &mut rest[..stride];
        if y + 1 == h {
            current.copy_from_slice(above);
            continue;
        }
        let row = &pixels[y * w..][..w];
        let below = &pixels[(y + 1) * w..][..w];
        // Columns 0..w - 1 have a right neighbour; the last column is never an edge. The
        // edge flags first (a loop the compiler vectorises), then the running sums.
        edges.clear();
        edges.extend(row.windows(2).zip(below).map(|(pair, &b)| {
            let dx = u16::from(pair[1].abs_diff(pair[0]));
            let dy = u16::from(b.abs_diff(pair[0]));
            u8::from(dx + dy >= threshold)
        }));
        let mut run = 0u32;
        for ((out, &up), &e) in current[1..].iter_mut().zip(&above[1..]).zip(edges.iter()) {
            run += u32::from(e);
            *out = up + run;
        }
        current[w] = above[w] + run;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A `w` x `h` frame of grey 120 with a checkerboard over `side` px at (x0, y0), of cells a
    /// twelfth of that (at least 3 px), as the marker's blocks scale with it.
    fn frame_with_pattern(w: usize, h: usize, x0: usize, y0: usize, side: usize) -> Vec<u8> {
        let mut f = vec![120u8; w * h];
        for y in y0..y0 + side {
            for x in x0..x0 + side {
                let cell = (side / 12).max(3);
                f[y * w + x] = if ((x - x0) / cell + (y - y0) / cell).is_multiple_of(2) {
                    20
                } else {
                    230
                };
            }
        }
        f
    }

    #[test]
    fn edge_integral_counts_strong_steps_only() {
        let mut f = vec![100u8; 4 * 3];
        f[1] = 200; // steps of 100 to its left neighbour's right and below
        let mut integral = Vec::new();
        edge_integral(&f, 4, 3, 60, &mut integral, &mut Vec::new());
        // Edges at (0, 0) (dx = 100) and (1, 0) (dx = 100, dy = 100): 2 in all.
        assert_eq!(integral[3 * 5 + 4], 2);
        assert_eq!(integral[5 + 1], 1);
        edge_integral(&f, 4, 3, 250, &mut integral, &mut Vec::new());
        assert_eq!(integral[3 * 5 + 4], 0);
    }

    #[test]
    fn finds_a_dense_pattern_with_its_size_and_nothing_in_flat_frames() {
        let (w, h) = (320, 240);
        let mut finder = CandidateFinder::default();
        let mut out = Vec::new();
        let p = CandidateParams::default();
        for (x0, y0, side) in [(40, 30, 40), (200, 120, 70), (10, 150, 24), (60, 20, 200)] {
            let f = frame_with_pattern(w, h, x0, y0, side);
            finder.find(&f, w, h, &p, &mut out);
            let best = out.first().expect("a candidate");
            let centre = [
                x0 as f64 + (side as f64 - 1.0) / 2.0,
                y0 as f64 + (side as f64 - 1.0) / 2.0,
            ];
            let off = (best.center_px[0] - centre[0]).hypot(best.center_px[1] - centre[1]);
            assert!(off <= 0.2 * side as f64, "{side} px: {best:?}");
            assert!(
                (0.7..=1.4).contains(&(best.side_px / side as f64)),
                "{side} px: {best:?}"
            );
            assert!(out.len() <= p.max_candidates);
        }
        finder.find(&vec![120u8; w * h], w, h, &p, &mut out);
        assert!(out.is_empty());
        for (fw, fh) in [(0, 0), (1, 1), (1, 50), (50, 1), (3, 3)] {
            finder.find(&vec![0u8; fw * fh], fw, fh, &p, &mut out);
            assert!(out.is_empty(), "{fw}x{fh}");
        }
        // A short buffer is refused, not read past.
        finder.find(&[0u8; 10], 320, 240, &p, &mut out);
        assert!(out.is_empty());
    }
}
