//! What the `lvs` benches share: a seeded random source for the synthetic frames.

use lvs::detect::testframes::Draw;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

/// The benches' random source (ChaCha8, seeded).
pub struct Rng8(pub ChaCha8Rng);

impl Draw for Rng8 {
    fn uniform(&mut self, range: std::ops::Range<f64>) -> f64 {
        self.0.random_range(range)
    }
    fn int(&mut self, range: std::ops::Range<i32>) -> i32 {
        self.0.random_range(range)
    }
    fn chance(&mut self, p: f64) -> bool {
        self.0.random_bool(p)
    }
}
