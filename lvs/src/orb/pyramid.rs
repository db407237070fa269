//! Image pyramid and descriptor smoothing, bit for bit as OpenCV's ORB does them.
//!
//! Each level is the previous one resized with `INTER_LINEAR_EXACT` (bilinear, 8-bit fixed-point
//! weights). Descriptors sample the level after `GaussianBlur(7x7, σ = 2, BORDER_REFLECT_101)`;
//! ORB applies it to a sub-matrix of its padded pyramid, for which OpenCV skips its bit-exact
//! fixed-point Gaussian and runs the generic separable filter: `f32` kernel, `f32` row then
//! column sums, rounded half to even. That is what is reproduced here (checked against
//! `cv2.sepFilter2D` on the benchmark frames: identical).

/// Fractional bits of the bilinear and Gaussian weights.
const WEIGHT_BITS: u32 = 8;
/// Weight of a whole source pixel (1.0 in fixed point).
const WEIGHT_ONE: u16 = 1 << WEIGHT_BITS;
/// Rounding constant of a two-pass (16 fractional bits) fixed-point sum.
const ROUND_TWO_PASS: u32 = 1 << (2 * WEIGHT_BITS - 1);

/// Half width of the Gaussian kernel, pixels (7 taps).
const GAUSS_RADIUS_PX: usize = 3;
/// Standard deviation of the Gaussian, pixels.
const GAUSS_SIGMA_PX: f64 = 2.0;

/// One axis of a bilinear resize: for each destination index the two source indices and the
/// fixed-point weight of the second one.
#[derive(Clone, Debug, Default)]
struct AxisMap {
    first: Vec<usize>,
    second: Vec<usize>,
    weight_second: Vec<u16>,
}

impl AxisMap {
    /// Fills the map for `src_len -> dst_len` with OpenCV's pixel-centre convention
    /// (`src = (dst + 0.5) * src_len / dst_len - 0.5`, clamped to the image).
    fn fill(&mut self, src_len: usize, dst_len: usize) {
        self.first.clear();
        self.second.clear();
        self.weight_second.clear();
        if src_len == 0 || dst_len == 0 {
            return;
        }
        // OpenCV takes the inverse of dst/src rather than src/dst; keep its rounding.
        let scale = 1.0 / (dst_len as f64 / src_len as f64);
        let last = src_len - 1;
        for d in 0..dst_len {
            let f = (d as f64 + 0.5) * scale - 0.5;
            let floor = f.floor();
            let (index, frac) = if floor < 0.0 {
                (0, 0.0)
            } else if floor as usize >= last {
                (last, 0.0)
            } else {
                (floor as usize, f - floor)
            };
            let weight = (frac * f64::from(WEIGHT_ONE)).round_ties_even() as u16;
            self.first.push(index);
            self.second.push((index + 1).min(last));
            self.weight_second.push(weight.min(WEIGHT_ONE));
        }
    }
}

/// Reusable buffers of [`resize_bilinear`].
#[derive(Clone, Debug, Default)]
pub(crate) struct ResizeScratch {
    x_map: AxisMap,
    y_map: AxisMap,
    /// One source-width row blended vertically (fixed point, 8 fractional bits).
    column_blend: Vec<u16>,
}

/// Resizes `src` (`src_w` x `src_h`, row-major) into `dst` (`dst_w` x `dst_h`), bilinear with
/// OpenCV's `INTER_LINEAR_EXACT` rounding. `dst` is resized to fit; no allocation once warm.
///
/// OpenCV blends horizontally first; blending vertically first gives the same result because
/// both products are exact integers and only the final sum is rounded, and it lets the vertical
/// pass run over contiguous memory (vectorised) leaving one gather per output pixel.
pub(crate) fn resize_bilinear(
    src: &[u8],
    src_w: usize,
    src_h: usize,
    dst: &mut Vec<u8>,
    dst_w: usize,
    dst_h: usize,
    scratch: &mut ResizeScratch,
) {
    dst.clear();
    dst.resize(dst_w * dst_h, 0);
    if src_w == 0 || src_h == 0 || dst_w == 0 || dst_h == 0 || src.len() < src_w * src_h {
        return;
    }
    scratch.x_map.fill(src_w, dst_w);
    scratch.y_map.fill(src_h, dst_h);
    // One pixel of padding repeats the last column, so each output reads an adjacent pair with
    // one bounds check; where a pair would leave the row its second weight is 0 anyway.
    scratch.column_blend.clear();
    scratch.column_blend.resize(src_w + 1, 0);
    let (x_map, y_map, blend) = (&scratch.x_map, &scratch.y_map, &mut scratch.column_blend);
    for (dy, dst_row) in dst.chunks_exact_mut(dst_w).enumerate() {
        let top = &src[y_map.first[dy] * src_w..][..src_w];
        let bottom = &src[y_map.second[dy] * src_w..][..src_w];
        let wy1 = y_map.weight_second[dy];
        let wy0 = WEIGHT_ONE - wy1;
        for ((b, &t), &u) in blend.iter_mut().zip(top).zip(bottom) {
            *b = u16::from(t) * wy0 + u16::from(u) * wy1;
        }
        blend[src_w] = blend[src_w - 1];
        for ((out, &i0), &wx1) in dst_row
            .iter_mut()
            .zip(&x_map.first)
            .zip(&x_map.weight_second)
        {
            let pair = &blend[i0..i0 + 2];
            let wx0 = WEIGHT_ONE - wx1;
            let sum = u32::from(pair[0]) * u32::from(wx0) + u32::from(pair[1]) * u32::from(wx1);
            *out = ((sum + ROUND_TWO_PASS) >> (2 * WEIGHT_BITS)) as u8;
        }
    }
}

/// Index `i` mirrored into `[0, len)` without repeating the edge pixel (OpenCV's
/// `BORDER_REFLECT_101`); `len` must be positive.
fn reflect_101(i: isize, len: usize) -> usize {
    if len <= 1 {
        return 0;
    }
    let period = 2 * (len as isize - 1);
    let m = i.rem_euclid(period);
    if m < len as isize {
        m as usize
    } else {
        (period - m) as usize
    }
}

/// The Gaussian kernel and the reusable buffers of [`gaussian_blur`].
#[derive(Debug, Clone)]
pub(crate) struct Blur {
    /// OpenCV's `getGaussianKernel(7, 2, CV_32F)`.
    kernel: [f32; 2 * GAUSS_RADIUS_PX + 1],
    /// Horizontally smoothed source rows of the region's columns.
    rows: Vec<f32>,
    /// One source row's pixels as `f32`, converted once for all seven taps.
    row_f32: Vec<f32>,
}

impl Default for Blur {
    fn default() -> Self {
        // As getGaussianKernel for an f32 kernel: taps rounded to f32, summed in f64, scaled.
        let r = GAUSS_RADIUS_PX as f64;
        let scale_2x = -0.5 / (GAUSS_SIGMA_PX * GAUSS_SIGMA_PX);
        let raw: [f32; 2 * GAUSS_RADIUS_PX + 1] = std::array::from_fn(|i| {
            let x = i as f64 - r;
            (scale_2x * x * x).exp() as f32
        });
        let inv_sum = 1.0 / raw.iter().map(|&t| f64::from(t)).sum::<f64>();
        Self {
            kernel: raw.map(|t| (f64::from(t) * inv_sum) as f32),
            rows: Vec::new(),
            row_f32: Vec::new(),
        }
    }
}

/// Adding then removing this rounds a non-negative `f32` below 2^22 to the nearest integer,
/// ties to even (as `cvRound`), and the sum's bit pattern then holds the integer: unlike
/// `round_ties_even()` (a libm call on baseline x86-64) it vectorises.
const ROUND_MAGIC: f32 = 12_582_912.0; // 1.5 * 2^23
const ROUND_MAGIC_BITS: u32 = 0x4B40_0000;

/// A rectangle of pixels: rows `rows.0..rows.1`, columns `cols.0..cols.1`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct Region {
    pub rows: (usize, usize),
    pub cols: (usize, usize),
}

/// Smooths `region` of `src` (`w` x `h`) with the 7x7 σ = 2 Gaussian into the same pixels of
/// `dst` (resized to `w * h`; pixels outside the region are left as they were). Reflect-101
/// border; the region is clipped to the image.
pub(crate) fn gaussian_blur(
    src: &[u8],
    w: usize,
    h: usize,
    region: Region,
    dst: &mut Vec<u8>,
    blur: &mut Blur,
) {
    dst.resize(w * h, 0);
    let (row_begin, row_end) = (region.rows.0, region.rows.1.min(h));
    let (col_begin, col_end) = (region.cols.0, region.cols.1.min(w));
    if row_begin >= row_end || col_begin >= col_end || src.len() < w * h {
        return;
    }
    let kernel = blur.kernel;
    let n_cols = col_end - col_begin;
    // Horizontal pass over the source rows the band needs: row_begin - 3 ..= row_end + 2.
    let n_src_rows = row_end - row_begin + 2 * GAUSS_RADIUS_PX;
    blur.rows.clear();
    blur.rows.resize(n_src_rows * n_cols, 0.0);
    for (k, out) in blur.rows.chunks_exact_mut(n_cols).enumerate() {
        let y = reflect_101((row_begin + k) as isize - GAUSS_RADIUS_PX as isize, h);
        horizontal_gauss(
            &src[y * w..(y + 1) * w],
            col_begin,
            &kernel,
            &mut blur.row_f32,
            out,
        );
    }
    // Vertical pass, taps summed in order as OpenCV's column filter does.
    for (k, dst_row) in dst
        .chunks_exact_mut(w)
        .skip(row_begin)
        .take(row_end - row_begin)
        .enumerate()
    {
        let t: [&[f32]; 7] =
            std::array::from_fn(|j| &blur.rows[(k + j) * n_cols..(k + j + 1) * n_cols]);
        let out = &mut dst_row[col_begin..col_end];
        for i in 0..n_cols {
            let mut sum = 0.0f32;
            sum += kernel[0] * t[0][i];
            sum += kernel[1] * t[1][i];
            sum += kernel[2] * t[2][i];
            sum += kernel[3] * t[3][i];
            sum += kernel[4] * t[4][i];
            sum += kernel[5] * t[5][i];
            sum += kernel[6] * t[6][i];
            // Saturating cast of the value rounded half to even (cvRound + saturate_cast); the
            // sum is never negative.
            out[i] = ((sum + ROUND_MAGIC).to_bits().wrapping_sub(ROUND_MAGIC_BITS)).min(255) as u8;
        }
    }
}

/// Columns `col_begin..col_begin + out.len()` of one row through the 7-tap kernel, reflect-101
/// at both ends of the row, taps summed in order.
fn horizontal_gauss(
    row: &[u8],
    col_begin: usize,
    kernel: &[f32; 7],
    row_f32: &mut Vec<f32>,
    out: &mut [f32],
) {
    let w = row.len();
    let r = GAUSS_RADIUS_PX;
    let n = out.len();
    if col_begin >= r && col_begin + n + r <= w {
        row_f32.clear();
        row_f32.extend(
            row[col_begin - r..col_begin + n + r]
                .iter()
                .map(|&v| f32::from(v)),
        );
        let p: [&[f32]; 7] = std::array::from_fn(|j| &row_f32[j..j + n]);
        for (i, o) in out.iter_mut().enumerate() {
            let mut sum = 0.0f32;
            sum += kernel[0] * p[0][i];
            sum += kernel[1] * p[1][i];
            sum += kernel[2] * p[2][i];
            sum += kernel[3] * p[3][i];
            sum += kernel[4] * p[4][i];
            sum += kernel[5] * p[5][i];
            sum += kernel[6] * p[6][i];
            *o = sum;
        }
        return;
    }
    for (i, o) in out.iter_mut().enumerate() {
        let x = (col_begin + i) as isize;
        let mut sum = 0.0f32;
        for (j, &k) in kernel.iter().enumerate() {
            sum += k * f32::from(row[reflect_101(x + j as isize - r as isize, w)]);
        }
        *o = sum;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reflect_101_mirrors_without_repeating_the_edge() {
        let got: Vec<usize> = (-3..8).map(|i| reflect_101(i, 5)).collect();
        assert_eq!(got, vec![3, 2, 1, 0, 1, 2, 3, 4, 3, 2, 1]);
        assert_eq!(reflect_101(-2, 1), 0);
    }

    #[test]
    fn resize_keeps_flat_images_flat_and_halves_a_ramp() {
        let mut s = ResizeScratch::default();
        let mut dst = Vec::new();
        resize_bilinear(&[77; 20 * 10], 20, 10, &mut dst, 17, 8, &mut s);
        assert!(dst.iter().all(|&v| v == 77));
        // 2:1 downscale of a ramp averages neighbour pairs: (2x + 2x+1) / 2 rounds up.
        let ramp: Vec<u8> = (0..8).flat_map(|_| 0..8u8).map(|v| v * 10).collect();
        resize_bilinear(&ramp, 8, 8, &mut dst, 4, 4, &mut s);
        assert_eq!(&dst[..4], &[5, 25, 45, 65]);
    }

    #[test]
    fn blur_keeps_flat_images_flat_and_spreads_an_impulse() {
        let mut s = Blur::default();
        let mut dst = Vec::new();
        gaussian_blur(
            &[200; 9 * 9],
            9,
            9,
            Region {
                rows: (0, 9),
                cols: (0, 9),
            },
            &mut dst,
            &mut s,
        );
        assert!(dst.iter().all(|&v| v == 200));
        let mut impulse = vec![0u8; 15 * 15];
        impulse[7 * 15 + 7] = 255;
        gaussian_blur(
            &impulse,
            15,
            15,
            Region {
                rows: (0, 15),
                cols: (0, 15),
            },
            &mut dst,
            &mut s,
        );
        // Centre weight (0.2161...)^2 of 255 = 11.9.
        assert_eq!(dst[7 * 15 + 7], 12);
        assert!((Blur::default().kernel.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert_eq!(dst[7 * 15 + 6], dst[7 * 15 + 8]);
        assert_eq!(dst[0], 0);
    }
}
