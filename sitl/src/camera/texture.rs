//! The camera's textures: the procedural ground (value-noise grass and gravel with dark and light
//! clutter that could fool a detector), the mip pyramids the renderer samples, and a built-in
//! marker image. Pure and deterministic from the seed.

use image::GrayImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Side of the square ground texture, texels (a power of two: it tiles by masking).
pub const GROUND_TEXTURE_PX: usize = 2048;
/// Ground covered by one texel, metres: the texture tiles every 40.96 m.
pub const GROUND_TEXEL_M: f64 = 0.02;

/// A square, power-of-two texture that wraps around, with its mip pyramid (level k is
/// `size >> k` texels on a side, each the mean of 2x2 texels of level k-1, down to 1x1), packed
/// into one atlas of constant row stride so that a texel's address needs no variable shift:
/// level 0 at the top, below it level 1 at the left, then levels 2, 3, ... side by side.
#[derive(Debug, Clone)]
pub struct MipAtlas {
    /// The atlas, row-major, `size` texels per row and `size + size / 2` rows.
    pub texels: Vec<u8>,
    /// Per level: where its texel (0, 0) sits in `texels`, and its side minus one (a mask).
    pub levels: Vec<(usize, u32)>,
    /// log2 of the side of level 0, which is also the atlas' row stride.
    pub size_log2: u32,
}

impl MipAtlas {
    /// The pyramid of a `size x size` row-major texture, `size` a power of two.
    pub fn new(level0: Vec<u8>, size: usize) -> Self {
        debug_assert!(size.is_power_of_two() && level0.len() == size * size);
        let mut texels = vec![0u8; size * (size + size / 2)];
        texels[..size * size].copy_from_slice(&level0);
        let mut levels = vec![(0, (size - 1) as u32)];
        let mut prev = level0;
        let (mut side, mut column) = (size, 0);
        while side > 1 {
            let half = side / 2;
            let mut next = vec![0u8; half * half];
            for y in 0..half {
                for x in 0..half {
                    let at =
                        |dx: usize, dy: usize| u32::from(prev[(2 * y + dy) * side + 2 * x + dx]);
                    next[y * half + x] =
                        ((at(0, 0) + at(1, 0) + at(0, 1) + at(1, 1) + 2) / 4) as u8;
                }
            }
            let origin = size * size + column;
            for (y, row) in next.chunks_exact(half).enumerate() {
                texels[origin + y * size..origin + y * size + half].copy_from_slice(row);
            }
            levels.push((origin, (half - 1) as u32));
            column += half;
            prev = next;
            side = half;
        }
        Self {
            texels,
            levels,
            size_log2: size.trailing_zeros(),
        }
    }

    /// The texel (`row`, `column`) of `level`; both coordinates wrap around.
    #[inline(always)]
    pub fn texel(&self, level: usize, row: u32, column: u32) -> u8 {
        let (origin, mask) = self.levels[level];
        self.texels[origin + (((row & mask) as usize) << self.size_log2) + (column & mask) as usize]
    }
}

/// An image of any size with its mip pyramid, sampled bilinearly with clamp-to-edge.
#[derive(Debug, Clone)]
pub struct ClampMips {
    /// `(width, height, texels)` per level, level 0 the image itself.
    pub levels: Vec<(usize, usize, Vec<f32>)>,
}

impl ClampMips {
    /// The pyramid of `image` (non-empty): each level halves each side (rounding up, at least 1).
    pub fn new(image: &GrayImage) -> Self {
        let (w, h) = (image.width() as usize, image.height() as usize);
        let level0: Vec<f32> = image.as_raw().iter().map(|&v| f32::from(v)).collect();
        let mut levels = vec![(w, h, level0)];
        loop {
            let (pw, ph, prev) = &levels[levels.len() - 1];
            let (pw, ph) = (*pw, *ph);
            if pw == 1 && ph == 1 {
                break;
            }
            let (nw, nh) = (pw.div_ceil(2), ph.div_ceil(2));
            let mut next = vec![0.0; nw * nh];
            for y in 0..nh {
                for x in 0..nw {
                    let (x0, y0) = (2 * x, 2 * y);
                    let (x1, y1) = ((x0 + 1).min(pw - 1), (y0 + 1).min(ph - 1));
                    next[y * nw + x] = 0.25
                        * (prev[y0 * pw + x0]
                            + prev[y0 * pw + x1]
                            + prev[y1 * pw + x0]
                            + prev[y1 * pw + x1]);
                }
            }
            levels.push((nw, nh, next));
        }
        Self { levels }
    }

    /// The level whose texel best matches `texels_per_pixel` level-0 texels per image pixel.
    pub fn level_for(&self, texels_per_pixel: f64) -> usize {
        if texels_per_pixel.is_nan() || texels_per_pixel <= 1.0 {
            return 0;
        }
        (texels_per_pixel.log2().round() as usize).min(self.levels.len() - 1)
    }

    /// Bilinear samples of `level` at (`s[i]`, `t[i]`) in [0, 1) across and down the image,
    /// `N` at a time: the coordinates of every point first (this vectorises), then the loads.
    #[inline(always)]
    pub fn sample<const N: usize>(&self, level: usize, s: &[f32; N], t: &[f32; N]) -> [f32; N] {
        let (w, h, texels) = &self.levels[level];
        let mut at = [[0usize; 4]; N];
        let (mut fx, mut fy) = ([0.0f32; N], [0.0f32; N]);
        for i in 0..N {
            let x = (s[i] * *w as f32 - 0.5).clamp(0.0, (*w - 1) as f32);
            let y = (t[i] * *h as f32 - 0.5).clamp(0.0, (*h - 1) as f32);
            let (x0, y0) = (x as usize, y as usize);
            let (x1, y1) = ((x0 + 1).min(*w - 1), (y0 + 1).min(*h - 1));
            (fx[i], fy[i]) = (x - x0 as f32, y - y0 as f32);
            at[i] = [y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1];
        }
        let mut out = [0.0f32; N];
        for i in 0..N {
            let [t00, t01, t10, t11] = at[i].map(|k| texels[k]);
            let top = t00 + (t01 - t00) * fx[i];
            let bottom = t10 + (t11 - t10) * fx[i];
            out[i] = top + (bottom - top) * fy[i];
        }
        out
    }
}

/// SplitMix64 finaliser: a well-mixed hash of `x`.
fn mix64(mut x: u64) -> u64 {
    x = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    x ^ (x >> 31)
}

/// A value in [-1, 1) hashed from the seed and three integers.
fn hashed_unit(seed: u64, a: u64, b: u64, c: u64) -> f32 {
    let h = mix64(mix64(mix64(mix64(seed) ^ a) ^ b) ^ c);
    (h >> 40) as f32 / (1u64 << 23) as f32 - 1.0
}

/// Adds `amplitude` times one octave of tiling value noise with lattice cells of `cell` texels
/// (smoothstep interpolation) to `acc`, a `size x size` field.
fn add_value_noise(
    acc: &mut [f32],
    size: usize,
    cell: usize,
    amplitude: f32,
    seed: u64,
    octave: u64,
) {
    let period = size / cell;
    let lattice: Vec<f32> = (0..period * period)
        .map(|k| amplitude * hashed_unit(seed, octave, (k / period) as u64, (k % period) as u64))
        .collect();
    let weights: Vec<f32> = (0..cell)
        .map(|i| {
            let f = (i as f32 + 0.5) / cell as f32;
            f * f * (3.0 - 2.0 * f)
        })
        .collect();
    let mut row = vec![0.0f32; period + 1];
    for y in 0..size {
        let (j0, j1) = (y / cell, (y / cell + 1) % period);
        let wy = weights[y % cell];
        for i in 0..period {
            let a = lattice[j0 * period + i];
            row[i] = a + (lattice[j1 * period + i] - a) * wy;
        }
        row[period] = row[0];
        let out = &mut acc[y * size..(y + 1) * size];
        for (i, span) in out.chunks_exact_mut(cell).enumerate() {
            let (a, b) = (row[i], row[i + 1]);
            for (v, &wx) in span.iter_mut().zip(&weights) {
                *v += a + (b - a) * wx;
            }
        }
    }
}

/// A shape painted onto the ground, in texel coordinates (x east, y north).
enum Shape {
    /// An oriented rectangle: centre, half extents along its axes, axis direction (cos, sin).
    Rect {
        cx: f64,
        cy: f64,
        hx: f64,
        hy: f64,
        cos: f64,
        sin: f64,
    },
    /// A closed polygon (even-odd rule), possibly concave: sharp corners.
    Polygon(Vec<(f64, f64)>),
    /// A marker-like checkerboard of `cells x cells` squares inside a dark border.
    Checker {
        cx: f64,
        cy: f64,
        half: f64,
        cos: f64,
        sin: f64,
        cells: u32,
        bits: u64,
    },
}

impl Shape {
    /// The texel bounding box (x0, y0, x1, y1), inclusive-exclusive, possibly beyond the texture.
    fn bounds(&self) -> (i64, i64, i64, i64) {
        let (x0, y0, x1, y1) = match self {
            Shape::Rect { cx, cy, hx, hy, .. } => {
                let r = hx.hypot(*hy);
                (cx - r, cy - r, cx + r, cy + r)
            }
            Shape::Checker { cx, cy, half, .. } => {
                let r = half * std::f64::consts::SQRT_2;
                (cx - r, cy - r, cx + r, cy + r)
            }
            Shape::Polygon(points) => points.iter().fold(
                (f64::MAX, f64::MAX, f64::MIN, f64::MIN),
                |(a, b, c, d), &(x, y)| (a.min(x), b.min(y), c.max(x), d.max(y)),
            ),
        };
        (
            x0.floor() as i64,
            y0.floor() as i64,
            x1.ceil() as i64 + 1,
            y1.ceil() as i64 + 1,
        )
    }

    /// The gray of the shape at texel centre (x, y): `ink` inside, `None` outside. A checker has
    /// `ink` for its dark and `paper` for its light squares.
    fn paint(&self, x: f64, y: f64, ink: f32, paper: f32) -> Option<f32> {
        match self {
            Shape::Rect {
                cx,
                cy,
                hx,
                hy,
                cos,
                sin,
            } => {
                let (dx, dy) = (x - cx, y - cy);
                let (u, v) = (cos * dx + sin * dy, -sin * dx + cos * dy);
                (u.abs() <= *hx && v.abs() <= *hy).then_some(ink)
            }
            Shape::Checker {
                cx,
                cy,
                half,
                cos,
                sin,
                cells,
                bits,
            } => {
                let (dx, dy) = (x - cx, y - cy);
                let (u, v) = (cos * dx + sin * dy, -sin * dx + cos * dy);
                if u.abs() > *half || v.abs() > *half {
                    return None;
                }
                // A border of one cell's width, then the cells.
                let n = f64::from(*cells + 2);
                let i = ((u / half + 1.0) * 0.5 * n).floor().clamp(0.0, n - 1.0) as u32;
                let j = ((v / half + 1.0) * 0.5 * n).floor().clamp(0.0, n - 1.0) as u32;
                if i == 0 || j == 0 || i == cells + 1 || j == cells + 1 {
                    return Some(ink);
                }
                let bit = (j - 1) * cells + (i - 1);
                Some(if bits >> bit & 1 == 1 { ink } else { paper })
            }
            Shape::Polygon(points) => {
                let mut inside = false;
                let mut j = points.len() - 1;
                for i in 0..points.len() {
                    let ((xi, yi), (xj, yj)) = (points[i], points[j]);
                    if (yi > y) != (yj > y) && x < (xj - xi) * (y - yi) / (yj - yi) + xi {
                        inside = !inside;
                    }
                    j = i;
                }
                inside.then_some(ink)
            }
        }
    }
}

/// The ground texture, `GROUND_TEXTURE_PX` square, row = north, column = east, tiling: grass and
/// dirt patches of value noise with gravel grain, and clutter with hard edges and sharp corners
/// (rectangles, painted lines, star-shaped blobs, marker-like checkerboards) in dark and light.
pub fn ground_texture(seed: u64) -> Vec<u8> {
    let n = GROUND_TEXTURE_PX;
    let m = 1.0 / GROUND_TEXEL_M;
    // Patches (grass or dirt) and detail.
    let mut region = vec![0.0f32; n * n];
    add_value_noise(&mut region, n, 512, 0.7, seed, 0);
    add_value_noise(&mut region, n, 256, 0.3, seed, 1);
    let mut detail = vec![0.0f32; n * n];
    for (octave, (cell, amplitude)) in [
        (64, 0.30),
        (32, 0.25),
        (16, 0.2),
        (8, 0.2),
        (4, 0.2),
        (2, 0.2),
    ]
    .into_iter()
    .enumerate()
    {
        add_value_noise(&mut detail, n, cell, amplitude, seed, 2 + octave as u64);
    }
    let mut gray: Vec<f32> = region
        .iter()
        .zip(&detail)
        .enumerate()
        .map(|(k, (&r, &d))| {
            let dirt = ((r - 0.1) / 0.25).clamp(0.0, 1.0);
            let dirt = dirt * dirt * (3.0 - 2.0 * dirt);
            let grain = hashed_unit(seed, 100, k as u64, 0);
            let base = 85.0 + 65.0 * dirt;
            base + (45.0 - 10.0 * dirt) * d + (14.0 + 14.0 * dirt) * grain
        })
        .collect();

    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(7);
    let size_m = n as f64 * GROUND_TEXEL_M;
    let area_m2 = size_m * size_m;
    let mut shapes: Vec<(Shape, f32, f32)> = Vec::new();
    let ink = |rng: &mut ChaCha8Rng| -> f32 {
        if rng.random_bool(0.5) {
            rng.random_range(12.0..60.0)
        } else {
            rng.random_range(175.0..245.0)
        }
    };
    let place = |rng: &mut ChaCha8Rng| {
        (
            rng.random_range(0.0..n as f64),
            rng.random_range(0.0..n as f64),
        )
    };
    // Rectangles, 0.1 to 1.2 m a side.
    for _ in 0..(area_m2 / 14.0) as usize {
        let (cx, cy) = place(&mut rng);
        let angle: f64 = rng.random_range(0.0..std::f64::consts::PI);
        let shape = Shape::Rect {
            cx,
            cy,
            hx: 0.5 * m * rng.random_range(0.1..1.2),
            hy: 0.5 * m * rng.random_range(0.1..1.2),
            cos: angle.cos(),
            sin: angle.sin(),
        };
        shapes.push((shape, ink(&mut rng), 0.0));
    }
    // Painted lines and cracks: 0.5 to 6 m long, 2 to 12 cm wide.
    for _ in 0..(area_m2 / 35.0) as usize {
        let (cx, cy) = place(&mut rng);
        let angle: f64 = rng.random_range(0.0..std::f64::consts::PI);
        let shape = Shape::Rect {
            cx,
            cy,
            hx: 0.5 * m * rng.random_range(0.5..6.0),
            hy: 0.5 * m * rng.random_range(0.02..0.12),
            cos: angle.cos(),
            sin: angle.sin(),
        };
        shapes.push((shape, ink(&mut rng), 0.0));
    }
    // Star-shaped blobs with sharp corners, 0.05 to 0.6 m in radius.
    for _ in 0..(area_m2 / 20.0) as usize {
        let (cx, cy) = place(&mut rng);
        let radius = m * rng.random_range(0.05..0.6);
        let corners = rng.random_range(3..10);
        let spin: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let points = (0..corners)
            .map(|k| {
                let a = spin + std::f64::consts::TAU * k as f64 / corners as f64;
                let r = radius * rng.random_range(0.35..1.0);
                (cx + r * a.cos(), cy + r * a.sin())
            })
            .collect();
        shapes.push((Shape::Polygon(points), ink(&mut rng), 0.0));
    }
    // Marker-like decoys: checkerboards in a dark border, 0.2 to 0.6 m.
    for _ in 0..(area_m2 / 100.0) as usize {
        let (cx, cy) = place(&mut rng);
        let angle: f64 = rng.random_range(0.0..std::f64::consts::TAU);
        let shape = Shape::Checker {
            cx,
            cy,
            half: 0.5 * m * rng.random_range(0.2..0.6),
            cos: angle.cos(),
            sin: angle.sin(),
            cells: rng.random_range(2..6),
            bits: rng.random(),
        };
        shapes.push((
            shape,
            rng.random_range(10.0..40.0),
            rng.random_range(200.0..245.0),
        ));
    }
    let size = n as i64;
    for (shape, ink, paper) in &shapes {
        let (x0, y0, x1, y1) = shape.bounds();
        for y in y0..y1 {
            for x in x0..x1 {
                if let Some(value) = shape.paint(x as f64 + 0.5, y as f64 + 0.5, *ink, *paper) {
                    let at = (y.rem_euclid(size) * size + x.rem_euclid(size)) as usize;
                    // Keep a little of the ground's grain on the paint.
                    gray[at] = value + 0.15 * (gray[at] - 100.0);
                }
            }
        }
    }
    gray.iter()
        .map(|&v| v.round().clamp(0.0, 255.0) as u8)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ground_is_deterministic_textured_and_seeded() {
        let a = ground_texture(1);
        assert_eq!(a.len(), GROUND_TEXTURE_PX * GROUND_TEXTURE_PX);
        assert_eq!(a, ground_texture(1));
        assert_ne!(a, ground_texture(2));
        let mean = a.iter().map(|&v| f64::from(v)).sum::<f64>() / a.len() as f64;
        let var = a
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / a.len() as f64;
        assert!((70.0..150.0).contains(&mean), "{mean}");
        assert!(var.sqrt() > 20.0, "textured: std {}", var.sqrt());
        let dark = a.iter().filter(|&&v| v < 50).count();
        let light = a.iter().filter(|&&v| v > 190).count();
        assert!(
            dark > 10_000 && light > 10_000,
            "clutter: {dark} dark, {light} light"
        );
    }

    #[test]
    fn mips_halve_to_one_texel_and_keep_the_mean() {
        let tex = ground_texture(3);
        let mips = MipAtlas::new(tex.clone(), GROUND_TEXTURE_PX);
        assert_eq!(mips.levels.len(), 12);
        assert_eq!(mips.levels[11].1, 0, "1x1");
        let mean = tex.iter().map(|&v| f64::from(v)).sum::<f64>() / tex.len() as f64;
        assert!((f64::from(mips.texel(11, 7, 9)) - mean).abs() < 2.0);
        // The atlas reads back the texels, wrapping.
        let n = GROUND_TEXTURE_PX as u32;
        for (row, column) in [(0, 0), (5, 9), (2047, 3), (1000, 2047), (8, 8), (13, 1999)] {
            let expected = tex[(row * n + column) as usize];
            assert_eq!(mips.texel(0, row, column), expected);
            assert_eq!(mips.texel(0, row + n, column.wrapping_sub(n)), expected);
        }
        let two = (u32::from(tex[0])
            + u32::from(tex[1])
            + u32::from(tex[2048])
            + u32::from(tex[2049])
            + 2)
            / 4;
        assert_eq!(u32::from(mips.texel(1, 0, 0)), two);
        assert_eq!(mips.texel(1, 1024, 1025), mips.texel(1, 0, 1));
        // Levels side by side below level 0, none overlapping.
        let origins: Vec<usize> = mips.levels.iter().map(|l| l.0).collect();
        assert_eq!(
            &origins[..4],
            &[0, 2048 * 2048, 2048 * 2048 + 1024, 2048 * 2048 + 1536]
        );
        assert_eq!(origins[11], 2048 * 2048 + 2046);

        let odd = GrayImage::from_fn(5, 3, |x, _| image::Luma([(x * 50) as u8]));
        let clamp = ClampMips::new(&odd);
        let sides: Vec<_> = clamp.levels.iter().map(|(w, h, _)| (*w, *h)).collect();
        assert_eq!(sides, [(5, 3), (3, 2), (2, 1), (1, 1)]);
        assert_eq!(clamp.sample(0, &[0.5], &[0.5]), [100.0], "the centre texel");
        assert_eq!(
            clamp.sample(0, &[0.0], &[0.0]),
            [0.0],
            "clamped at the edge"
        );
        let [between] = clamp.sample(0, &[0.4], &[0.5]);
        assert!(
            (between - 75.0).abs() < 1e-3,
            "between texels 1 and 2 (x = 1.5): {between}"
        );
        assert_eq!(clamp.level_for(0.5), 0);
        assert_eq!(clamp.level_for(4.0), 2);
        assert_eq!(clamp.level_for(1e9), 3);
        assert_eq!(clamp.level_for(f64::NAN), 0);
    }
}
