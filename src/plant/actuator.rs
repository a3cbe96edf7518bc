//! First-order actuator lag between the commanded and the applied throttle/brake command.
//!
//! `τ·u̇_a = u_cmd − u_a`, integrated exactly over a step of the zero-order-held command:
//! `u_a ← u_a + (u_cmd − u_a)·(1 − e^(−dt/τ))`. The factor is computed once per step size, so
//! the update is one multiply-add. `τ = 0` applies the command immediately.

/// One lagged scalar actuator.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FirstOrderLag {
    alpha: f64,
    value: f64,
}

impl FirstOrderLag {
    /// A lag of time constant `time_constant_s` sampled every `dt_s`.
    pub fn new(time_constant_s: f64, dt_s: f64) -> Self {
        let alpha = if time_constant_s > 0.0 {
            1.0 - (-dt_s / time_constant_s).exp()
        } else {
            1.0
        };
        Self { alpha, value: 0.0 }
    }

    pub fn reset(&mut self, value: f64) {
        self.value = value;
    }

    /// Advances one step towards `target` and returns the applied value.
    #[inline]
    pub fn step(&mut self, target: f64) -> f64 {
        self.value += (target - self.value) * self.alpha;
        self.value
    }

    pub fn value(&self) -> f64 {
        self.value
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reaches_63_percent_after_one_time_constant() {
        let mut a = FirstOrderLag::new(0.1, 0.001);
        for _ in 0..100 {
            a.step(1.0);
        }
        assert!(
            (a.value() - (1.0 - (-1.0f64).exp())).abs() < 1e-9,
            "{}",
            a.value()
        );
        let mut b = FirstOrderLag::new(0.0, 0.001);
        assert_eq!(b.step(-0.7), -0.7);
    }
}
