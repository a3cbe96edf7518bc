//! A stable hash of a run's per-step states and commands.
//!
//! Two runs are "the same" when every f64 they produced is bit-identical. FNV-1a over the IEEE
//! bit patterns (little-endian) is stable across platforms, processes and releases of Rust's
//! std hasher (which makes no such promise), and costs a few nanoseconds per value.

/// FNV-1a, 64 bit, over the bit patterns of f64 values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct TrajectoryHash(u64);

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

impl Default for TrajectoryHash {
    fn default() -> Self {
        Self(FNV_OFFSET)
    }
}

impl TrajectoryHash {
    /// Mixes one value in.
    pub fn push(&mut self, value: f64) {
        for byte in value.to_bits().to_le_bytes() {
            self.0 ^= u64::from(byte);
            self.0 = self.0.wrapping_mul(FNV_PRIME);
        }
    }

    /// Mixes a slice in, in order.
    pub fn push_all(&mut self, values: &[f64]) {
        values.iter().for_each(|&v| self.push(v));
    }

    /// Mixes in one control step: the plant's state after the step and the command that led to
    /// it. The in-process loop and the plant service both call this, in this order of fields,
    /// so equal hashes mean equal trajectories.
    pub fn push_step(
        &mut self,
        state: &crate::plant::VehicleState,
        command: &crate::control::CommandParts,
    ) {
        self.push_all(&[
            state.time_s,
            state.x_m,
            state.y_m,
            state.yaw_rad,
            state.steer_rad,
            state.speed_mps,
            state.measured_speed_mps,
            state.accel_mps2,
            state.distance_m,
            command.throttle_brake,
            command.steering_rate_radps,
            command.a_mpc,
            command.a_rl,
        ]);
    }

    /// The hash so far.
    pub fn value(&self) -> u64 {
        self.0
    }

    /// The hash as 16 lowercase hex digits (the form printed in JSON).
    pub fn hex(&self) -> String {
        format!("{:016x}", self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_is_stable_and_order_sensitive() {
        let mut a = TrajectoryHash::default();
        a.push_all(&[1.0, 2.0]);
        let mut b = TrajectoryHash::default();
        b.push_all(&[2.0, 1.0]);
        assert_ne!(a, b);
        // Pinned value: changing the hash breaks recorded results, so it must be deliberate.
        let mut z = TrajectoryHash::default();
        z.push(0.0);
        // FNV-1a of eight zero bytes.
        assert_eq!(z.hex(), "a8c7f832281a39c5");
        // -0.0 and 0.0 differ in bits, so they hash differently.
        let mut n = TrajectoryHash::default();
        n.push(-0.0);
        assert_ne!(n, z);
    }
}
