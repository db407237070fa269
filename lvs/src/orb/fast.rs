//! FAST-9 corners on the 16-pixel Bresenham circle of radius 3 with non-maximum suppression on
//! the FAST score, with OpenCV's definitions: a pixel `p` is a corner when 9 contiguous circle
//! pixels are all `> p + t` or all `< p - t`; its score is the largest `t` for which it still is;
//! a corner survives suppression when its score is strictly above all 8 neighbours' scores.

/// The circle, as `(dx, dy)` pixel offsets (y down), in OpenCV's order: from the pixel below,
/// counter-clockwise on screen.
const CIRCLE: [(isize, isize); 16] = [
    (0, 3),
    (1, 3),
    (2, 2),
    (3, 1),
    (3, 0),
    (3, -1),
    (2, -2),
    (1, -3),
    (0, -3),
    (-1, -3),
    (-2, -2),
    (-3, -1),
    (-3, 0),
    (-3, 1),
    (-2, 2),
    (-1, 3),
];
/// Radius of the circle, pixels.
pub(crate) const CIRCLE_RADIUS_PX: usize = 3;
/// Contiguous arc length that makes a corner.
const ARC_LEN: usize = 9;

/// A FAST corner in level pixel coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Corner {
    pub x: usize,
    pub y: usize,
    /// FAST score (largest threshold at which the pixel is still a corner).
    pub score: u8,
}

/// Reusable buffers of [`detect`].
#[derive(Clone, Debug, Default)]
pub(crate) struct FastScratch {
    /// Scores of three consecutive rows (ring), 0 where no corner.
    scores: [Vec<u8>; 3],
    /// Corner columns of the same three rows.
    columns: [Vec<usize>; 3],
    /// Early-rejection classes of the current row.
    classes: Vec<u8>,
}

/// Early-rejection class bits: some arc of brighter / darker pixels is still possible.
const DARKER: u8 = 1;
const BRIGHTER: u8 = 2;

/// Appends to `out` the suppressed FAST corners of `img` (`w` x `h`, row-major) whose position
/// lies in `[border, w - border) x [border, h - border)`, in raster order. `border` below 3 is
/// treated as 3 (the circle must fit).
pub(crate) fn detect(
    img: &[u8],
    w: usize,
    h: usize,
    threshold: u8,
    border: usize,
    scratch: &mut FastScratch,
    out: &mut Vec<Corner>,
) {
    let b = border.max(CIRCLE_RADIUS_PX);
    let min_side = b.saturating_mul(2).saturating_add(1);
    if w < min_side || h < min_side || img.len() < w * h {
        return;
    }
    // Scores are needed one pixel around the keypoint region, for the suppression, but only
    // where the circle fits; elsewhere they are 0 as in OpenCV.
    let r = CIRCLE_RADIUS_PX;
    let x_begin = (b - 1).max(r);
    let x_end = (w - b + 1).min(w - r);
    for ring in &mut scratch.scores {
        ring.clear();
        ring.resize(w, 0);
    }
    scratch.columns.iter_mut().for_each(Vec::clear);
    for y in (b - 1)..=(h - b) {
        let slot = y % 3;
        scratch.scores[slot].fill(0);
        scratch.columns[slot].clear();
        if y >= r && y < h - r {
            score_row(img, w, y, x_begin, x_end, threshold, scratch, slot);
        }
        if y > b {
            suppress_row(y - 1, b, w - b, scratch, out);
        }
    }
}

/// Scores row `y` for columns `x_begin..x_end` into ring slot `slot`.
#[allow(clippy::too_many_arguments)]
fn score_row(
    img: &[u8],
    w: usize,
    y: usize,
    x_begin: usize,
    x_end: usize,
    threshold: u8,
    scratch: &mut FastScratch,
    slot: usize,
) {
    let row = |dy: isize| -> &[u8] {
        let yy = (y as isize + dy) as usize;
        &img[yy * w..(yy + 1) * w]
    };
    let rows: [&[u8]; 7] = std::array::from_fn(|k| row(k as isize - 3));
    let n = x_end - x_begin;

    // Pass 1 (vectorised): the four opposite pairs (0, 8), (4, 12), (2, 10), (6, 14). Any arc of
    // 9 holds one pixel of every opposite pair, so each pair must hold a pixel of the arc's kind.
    let classes = &mut scratch.classes;
    classes.clear();
    classes.resize(n, 0);
    let classes = &mut classes[..n];
    let at = |k: usize| -> &[u8] {
        let (dx, dy) = CIRCLE[k];
        let start = (x_begin as isize + dx) as usize;
        &rows[(dy + 3) as usize][start..start + n]
    };
    let centre = &rows[3][x_begin..x_begin + n];
    let (p0, p8, p4, p12) = (at(0), at(8), at(4), at(12));
    let (p2, p10, p6, p14) = (at(2), at(10), at(6), at(14));
    for i in 0..n {
        let p = centre[i];
        let hi = p.saturating_add(threshold);
        let lo = p.saturating_sub(threshold);
        let b = |v: u8| v > hi;
        let d = |v: u8| v < lo;
        let bright = (b(p0[i]) | b(p8[i]))
            & (b(p4[i]) | b(p12[i]))
            & (b(p2[i]) | b(p10[i]))
            & (b(p6[i]) | b(p14[i]));
        let dark = (d(p0[i]) | d(p8[i]))
            & (d(p4[i]) | d(p12[i]))
            & (d(p2[i]) | d(p10[i]))
            & (d(p6[i]) | d(p14[i]));
        classes[i] = (u8::from(bright) * BRIGHTER) | (u8::from(dark) * DARKER);
    }

    // Pass 2: the full circle for the survivors, found eight columns at a time.
    let scores = &mut scratch.scores[slot];
    let columns = &mut scratch.columns[slot];
    let mut full_test = |i: usize, class: u8| {
        let x = x_begin + i;
        // The 7x7 neighbourhood as fixed-size rows: constant indices, no bounds checks.
        let win: [[u8; 7]; 7] = std::array::from_fn(|k| {
            let mut a = [0u8; 7];
            a.copy_from_slice(&rows[k][x - 3..x + 4]);
            a
        });
        let p = win[3][3];
        let circle: [u8; 16] = std::array::from_fn(|k| {
            let (dx, dy) = CIRCLE[k];
            win[(dy + 3) as usize][(dx + 3) as usize]
        });
        let hi = p.saturating_add(threshold);
        let lo = p.saturating_sub(threshold);
        let mut score = 0u8;
        let mut corner = false;
        if class & BRIGHTER != 0 && has_arc(mask(&circle, |v| v > hi)) {
            corner = true;
            score = score.max(best_arc_min(&circle, |v| i16::from(v) - i16::from(p)));
        }
        if class & DARKER != 0 && has_arc(mask(&circle, |v| v < lo)) {
            corner = true;
            score = score.max(best_arc_min(&circle, |v| i16::from(p) - i16::from(v)));
        }
        if corner {
            scores[x] = score;
            columns.push(x);
        }
    };
    let mut chunks = classes.chunks_exact(8);
    for (ci, chunk) in chunks.by_ref().enumerate() {
        let mut word = u64::from_le_bytes([
            chunk[0], chunk[1], chunk[2], chunk[3], chunk[4], chunk[5], chunk[6], chunk[7],
        ]);
        while word != 0 {
            let j = (word.trailing_zeros() / 8) as usize;
            full_test(ci * 8 + j, (word >> (8 * j)) as u8);
            word &= !(0xff << (8 * j));
        }
    }
    let tail_start = n - chunks.remainder().len();
    for (j, &class) in chunks.remainder().iter().enumerate() {
        if class != 0 {
            full_test(tail_start + j, class);
        }
    }
}

/// Bit `k` set when circle pixel `k` satisfies `pred`.
fn mask(circle: &[u8; 16], pred: impl Fn(u8) -> bool) -> u32 {
    circle
        .iter()
        .enumerate()
        .fold(0, |m, (k, &v)| m | (u32::from(pred(v)) << k))
}

/// Whether the 16-bit circular mask holds `ARC_LEN` contiguous set bits.
fn has_arc(m: u32) -> bool {
    let m = m | (m << 16); // unroll the circle
    let run2 = m & (m >> 1);
    let run4 = run2 & (run2 >> 2);
    let run8 = run4 & (run4 >> 4);
    run8 & (m >> (ARC_LEN - 1)) != 0
}

/// FAST score for one polarity: the best over all 9-arcs of the smallest `diff` on the arc,
/// minus one (the largest threshold for which `diff > threshold` holds on the whole arc).
fn best_arc_min(circle: &[u8; 16], diff: impl Fn(u8) -> i16) -> u8 {
    let d: [i16; 16 + ARC_LEN - 1] = std::array::from_fn(|k| diff(circle[k % 16]));
    let min2: [i16; 23] = std::array::from_fn(|k| d[k].min(d[k + 1]));
    let min4: [i16; 21] = std::array::from_fn(|k| min2[k].min(min2[k + 2]));
    let min8: [i16; 17] = std::array::from_fn(|k| min4[k].min(min4[k + 4]));
    let best = (0..16).map(|k| min8[k].min(d[k + 8])).max().unwrap_or(0);
    (best - 1).clamp(0, 255) as u8
}

/// Emits the corners of row `y` (the middle of the ring) in columns `x_lo..x_hi` that beat all
/// 8 neighbours.
fn suppress_row(y: usize, x_lo: usize, x_hi: usize, scratch: &FastScratch, out: &mut Vec<Corner>) {
    let above = &scratch.scores[(y + 2) % 3];
    let here = &scratch.scores[y % 3];
    let below = &scratch.scores[(y + 1) % 3];
    for &x in scratch.columns[y % 3]
        .iter()
        .filter(|&&x| x >= x_lo && x < x_hi)
    {
        let s = here[x];
        let beats = |row: &[u8]| s > row[x - 1] && s > row[x] && s > row[x + 1];
        if s > here[x - 1] && s > here[x + 1] && beats(above) && beats(below) {
            out.push(Corner { x, y, score: s });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn corners(img: &[u8], w: usize, h: usize, threshold: u8, border: usize) -> Vec<Corner> {
        let mut out = Vec::new();
        detect(
            img,
            w,
            h,
            threshold,
            border,
            &mut FastScratch::default(),
            &mut out,
        );
        out
    }

    /// A white square `[x0, x1) x [y0, y1)` on black, its edges softened by a 3x3 box blur as a
    /// camera's optics would. (A perfectly sharp square gives plateaus of equal scores along its
    /// corners, which strict suppression, OpenCV's too, removes entirely.)
    fn square(w: usize, h: usize, x0: usize, y0: usize, x1: usize, y1: usize) -> Vec<u8> {
        let inside = |x: usize, y: usize| (x0..x1).contains(&x) && (y0..y1).contains(&y);
        let mut img = vec![0u8; w * h];
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let n = (y - 1..=y + 1)
                    .flat_map(|yy| (x - 1..=x + 1).map(move |xx| (xx, yy)))
                    .filter(|&(xx, yy)| inside(xx, yy))
                    .count();
                img[y * w + x] = (n * 255 / 9) as u8;
            }
        }
        img
    }

    #[test]
    fn finds_the_four_corners_of_a_square_once_each() {
        let (w, h) = (64, 48);
        let img = square(w, h, 20, 14, 44, 34);
        let found = corners(&img, w, h, 20, 3);
        assert_eq!(found.len(), 4, "{found:?}");
        for (cx, cy) in [(20, 14), (43, 14), (20, 33), (43, 33)] {
            assert!(
                found
                    .iter()
                    .any(|c| c.x.abs_diff(cx) <= 1 && c.y.abs_diff(cy) <= 1),
                "no corner near ({cx}, {cy}) in {found:?}"
            );
        }
        // Without suppression a corner would fire on several neighbouring pixels; with it,
        // no two corners are neighbours.
        for a in &found {
            for b in &found {
                assert!(a == b || a.x.abs_diff(b.x) > 1 || a.y.abs_diff(b.y) > 1);
            }
        }
    }

    #[test]
    fn flat_images_and_straight_edges_have_no_corners() {
        for v in [0u8, 128, 255] {
            assert!(corners(&vec![v; 40 * 30], 40, 30, 20, 3).is_empty());
        }
        // A vertical edge: 8 of 16 pixels differ at most, never 9.
        let mut edge = vec![0u8; 40 * 30];
        for row in edge.chunks_exact_mut(40) {
            row[20..].fill(255);
        }
        assert!(corners(&edge, 40, 30, 20, 3).is_empty());
    }

    #[test]
    fn threshold_and_border_are_respected() {
        let (w, h) = (64, 48);
        let mut img = square(w, h, 20, 14, 44, 34);
        // Scale the contrast down to 60: the corner pixel differs from 9 contiguous circle pixels
        // by at most the full contrast, so a threshold of 60 (strict test) finds nothing.
        img.iter_mut()
            .for_each(|v| *v = 100 + (u16::from(*v) * 60 / 255) as u8);
        let found = corners(&img, w, h, 20, 3);
        assert_eq!(found.len(), 4);
        assert!(
            found.iter().all(|c| c.score >= 20 && c.score < 60),
            "{found:?}"
        );
        assert!(corners(&img, w, h, 60, 3).is_empty());
        // Corners closer to the image edge than the border are dropped: rows 14 and 33 are
        // outside [16, 32) with a border of 16, and no other corner appears at the cut.
        assert!(corners(&img, w, h, 20, 16).is_empty());
        assert_eq!(corners(&img, w, h, 20, 14).len(), 4);
    }

    #[test]
    fn arc_detection_needs_nine_contiguous_pixels_around_the_wrap() {
        assert!(has_arc(0x01ff));
        assert!(!has_arc(0x00ff));
        assert!(has_arc(0xf01f)); // 4 at the top end + 5 at the bottom end
        assert!(!has_arc(0xf00f));
        assert!(!has_arc(0x5555));
    }

    #[test]
    fn score_is_the_best_arc_minimum_minus_one() {
        let mut circle = [100u8; 16];
        for (k, v) in circle.iter_mut().enumerate().take(9) {
            *v = 150 + k as u8;
        }
        assert_eq!(best_arc_min(&circle, |v| i16::from(v) - 100), 49);
    }
}
