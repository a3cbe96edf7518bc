//! The speed sensor: true speed plus optional seeded Gaussian noise.
//!
//! One sample per control step from a `ChaCha8Rng`, so a seed reproduces the noise exactly.
//! With a zero standard deviation no random number is drawn and the reading is the true speed.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

#[derive(Debug, Clone)]
pub struct SpeedSensor {
    std_mps: f64,
    rng: ChaCha8Rng,
}

impl SpeedSensor {
    pub fn new(std_mps: f64, seed: u64) -> Self {
        Self {
            std_mps,
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    pub fn reseed(&mut self, seed: u64) {
        self.rng = ChaCha8Rng::seed_from_u64(seed);
    }

    /// A reading of `true_speed_mps`.
    #[inline]
    pub fn measure(&mut self, true_speed_mps: f64) -> f64 {
        if self.std_mps > 0.0 {
            let z: f64 = StandardNormal.sample(&mut self.rng);
            true_speed_mps + self.std_mps * z
        } else {
            true_speed_mps
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeded_and_unbiased() {
        let mut a = SpeedSensor::new(0.1, 9);
        let mut b = SpeedSensor::new(0.1, 9);
        let xs: Vec<f64> = (0..2000).map(|_| a.measure(5.0)).collect();
        let ys: Vec<f64> = (0..2000).map(|_| b.measure(5.0)).collect();
        assert_eq!(xs, ys);
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!((mean - 5.0).abs() < 0.01, "{mean}");
        assert!((var.sqrt() - 0.1).abs() < 0.01, "{var}");
        let mut off = SpeedSensor::new(0.0, 1);
        assert_eq!(off.measure(3.25), 3.25);
    }
}
