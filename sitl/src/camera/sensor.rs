//! What the sensor does to the rendered scene: box blur (optics), exposure gain and Gaussian
//! read noise, then quantisation to 8 bits. Pure; the noise is seeded.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// Length of the table of standard normal samples the noise is read from (a power of two).
const NOISE_TABLE_LEN: usize = 1 << 16;

/// Seeded Gaussian noise: a fixed table of standard normal samples, read from a fresh random
/// offset on every image row, so every pixel's noise is exactly Gaussian and independent of its
/// neighbours' in practice, at the cost of one table read.
#[derive(Debug, Clone)]
pub struct Noise {
    table: Vec<f32>,
    rng: ChaCha8Rng,
}

impl Noise {
    /// The noise of `seed`.
    pub fn new(seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        rng.set_stream(1);
        let table = (0..NOISE_TABLE_LEN)
            .map(|_| rng.sample::<f32, _>(StandardNormal))
            .collect();
        rng.set_stream(2);
        Self { table, rng }
    }
}

/// Box blur of radius `radius_px` (a (2r+1)^2 mean, edges clamped) of the `width x height`
/// image `pixels`, in place; `scratch` is reused.
pub fn box_blur(
    pixels: &mut [u8],
    width: usize,
    height: usize,
    radius_px: usize,
    scratch: &mut Vec<u32>,
) {
    if radius_px == 0 || pixels.is_empty() {
        return;
    }
    let r = radius_px;
    scratch.clear();
    scratch.resize(width * height, 0);
    // Horizontal running sums into scratch.
    for (src, dst) in pixels
        .chunks_exact(width)
        .zip(scratch.chunks_exact_mut(width))
    {
        let at = |i: isize| u32::from(src[i.clamp(0, width as isize - 1) as usize]);
        let mut sum: u32 = (-(r as isize)..=r as isize).map(at).sum();
        for (x, d) in dst.iter_mut().enumerate() {
            *d = sum;
            let x = x as isize;
            sum = sum + at(x + r as isize + 1) - at(x - r as isize);
        }
    }
    // Vertical running sums back into the pixels.
    let area = ((2 * r + 1) * (2 * r + 1)) as u32;
    for x in 0..width {
        let at = |j: isize| scratch[j.clamp(0, height as isize - 1) as usize * width + x];
        let mut sum: u32 = (-(r as isize)..=r as isize).map(at).sum();
        for y in 0..height {
            pixels[y * width + x] = ((sum + area / 2) / area) as u8;
            let y = y as isize;
            sum = sum + at(y + r as isize + 1) - at(y - r as isize);
        }
    }
}

/// Motion blur, in place: each pixel becomes the mean of the image along the segment from
/// -(du, dv) / 2 to (du, dv) / 2 pixels around it, where `smear(x, y)` gives (du, dv), the
/// image's motion at that pixel during the exposure; one whole-pixel sample per pixel of the
/// segment's length (at most `MAX_SMEAR_PX`), edges clamped. A pixel that moves under half a
/// pixel keeps its value. `scratch` is reused.
pub fn motion_blur(
    pixels: &mut [u8],
    width: usize,
    height: usize,
    smear: impl Fn(usize, usize) -> (f64, f64),
    scratch: &mut Vec<u8>,
) {
    scratch.clear();
    scratch.extend_from_slice(pixels);
    let at = |x: f64, y: f64| {
        let x = (x.round() as isize).clamp(0, width as isize - 1) as usize;
        let y = (y.round() as isize).clamp(0, height as isize - 1) as usize;
        u32::from(scratch[y * width + x])
    };
    for y in 0..height {
        for x in 0..width {
            let (du, dv) = smear(x, y);
            let length_px = du.abs().max(dv.abs()).min(MAX_SMEAR_PX);
            if !(length_px >= 0.5) {
                continue;
            }
            let taps = length_px.ceil() as usize + 1;
            let sum: u32 = (0..taps)
                .map(|k| {
                    let t = k as f64 / (taps - 1) as f64 - 0.5;
                    at(x as f64 + t * du, y as f64 + t * dv)
                })
                .sum();
            let n = taps as u32;
            pixels[y * width + x] = ((sum + n / 2) / n) as u8;
        }
    }
}

/// The longest smear [`motion_blur`] samples, pixels.
pub const MAX_SMEAR_PX: f64 = 64.0;

/// Multiplies every pixel by `gain`, adds `noise_std` gray levels of Gaussian noise (when
/// positive), rounds and clamps to 0..=255, in place.
pub fn expose(pixels: &mut [u8], width: usize, gain: f32, noise_std: f32, noise: &mut Noise) {
    if noise_std > 0.0 {
        let mask = NOISE_TABLE_LEN - 1;
        for row in pixels.chunks_exact_mut(width) {
            let offset = noise.rng.random::<u32>() as usize;
            for (i, p) in row.iter_mut().enumerate() {
                let n = noise.table[(offset + i) & mask];
                *p = (f32::from(*p) * gain + noise_std * n + 0.5).clamp(0.0, 255.0) as u8;
            }
        }
    } else if gain != 1.0 {
        let lut: Vec<u8> = (0..=255u8)
            .map(|v| (f32::from(v) * gain + 0.5).clamp(0.0, 255.0) as u8)
            .collect();
        for p in pixels.iter_mut() {
            *p = lut[usize::from(*p)];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blur_keeps_flat_images_and_spreads_a_dot() {
        let mut scratch = Vec::new();
        let mut flat = vec![77u8; 5 * 4];
        box_blur(&mut flat, 5, 4, 2, &mut scratch);
        assert!(flat.iter().all(|&v| v == 77));
        let mut dot = vec![0u8; 7 * 7];
        dot[3 * 7 + 3] = 225;
        box_blur(&mut dot, 7, 7, 1, &mut scratch);
        for y in 0..7 {
            for x in 0..7 {
                let near = (2..=4).contains(&x) && (2..=4).contains(&y);
                assert_eq!(dot[y * 7 + x], if near { 25 } else { 0 }, "({x}, {y})");
            }
        }
        // A radius beyond the image is the clamped mean; 1x1 works.
        let mut one = vec![9u8];
        box_blur(&mut one, 1, 1, 5, &mut scratch);
        assert_eq!(one, [9]);
    }

    #[test]
    fn motion_blur_smears_a_dot_along_the_motion_only() {
        let mut scratch = Vec::new();
        let (w, h) = (9, 5);
        let mut dot = vec![0u8; w * h];
        dot[2 * w + 4] = 240;
        let still = dot.clone();
        motion_blur(&mut dot, w, h, |_, _| (0.4, 0.0), &mut scratch);
        assert_eq!(dot, still, "under half a pixel: unchanged");
        // 3 px along u: 4 taps, a quarter of the dot each, within 1.5 px (rounded to whole
        // pixels) of it on its row.
        motion_blur(&mut dot, w, h, |_, _| (3.0, 0.0), &mut scratch);
        let row = &dot[2 * w..3 * w];
        let lit: Vec<usize> = (0..w).filter(|&x| row[x] > 0).collect();
        assert_eq!(lit.len(), 4, "{row:?}");
        assert!(
            lit.iter().all(|&x| (2..=6).contains(&x) && row[x] == 60),
            "{row:?}"
        );
        assert!(dot[..2 * w].iter().chain(&dot[3 * w..]).all(|&v| v == 0));
        let mut flat = vec![50u8; w * h];
        motion_blur(&mut flat, w, h, |_, _| (-2.0, 3.0), &mut scratch);
        assert!(flat.iter().all(|&v| v == 50));
        // Only the pixels that move are blurred.
        let mut half = still.clone();
        motion_blur(
            &mut half,
            w,
            h,
            |x, _| if x < 4 { (0.0, 0.0) } else { (4.0, 0.0) },
            &mut scratch,
        );
        assert_eq!(half[2 * w + 3], 0);
        assert!(half[2 * w + 4] < 240 && half[2 * w + 4] > 0);
    }

    #[test]
    fn gain_scales_and_saturates() {
        let mut noise = Noise::new(0);
        let mut p = vec![0, 10, 100, 200];
        expose(&mut p, 4, 1.5, 0.0, &mut noise);
        assert_eq!(p, [0, 15, 150, 255]);
    }

    #[test]
    fn noise_has_the_asked_spread_and_is_seeded() {
        let (w, h) = (256, 256);
        let run = |seed: u64| {
            let mut noise = Noise::new(seed);
            let mut p = vec![128u8; w * h];
            expose(&mut p, w, 1.0, 8.0, &mut noise);
            p
        };
        let p = run(4);
        assert_eq!(p, run(4));
        assert_ne!(p, run(5));
        let mean = p.iter().map(|&v| f64::from(v)).sum::<f64>() / p.len() as f64;
        let std = (p
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / p.len() as f64)
            .sqrt();
        assert!((mean - 128.0).abs() < 0.2, "{mean}");
        assert!((std - 8.0).abs() < 0.2, "{std}");
    }
}
