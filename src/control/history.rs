//! Fixed-capacity histories of scalars (past commands, actions, errors) for observations.
//!
//! A `Copy` ring buffer on the stack: the per-step path pushes and reads without allocating.

use crate::control::settings::MAX_HISTORY;

/// The last `len` values pushed, oldest first; zeros before the first pushes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct History {
    buf: [f64; MAX_HISTORY],
    len: usize,
    /// Index of the oldest value.
    head: usize,
}

impl History {
    /// A history of `len` zeros. Panics if `len` is 0 or above [`MAX_HISTORY`] (validated
    /// configs never ask for that).
    pub fn new(len: usize) -> Self {
        assert!(
            (1..=MAX_HISTORY).contains(&len),
            "history length {len} outside 1..={MAX_HISTORY}"
        );
        Self {
            buf: [0.0; MAX_HISTORY],
            len,
            head: 0,
        }
    }

    /// Number of values held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Never empty: a history holds at least one value.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Drops the oldest value and appends `value` as the newest.
    pub fn push(&mut self, value: f64) {
        self.buf[self.head] = value;
        self.head = (self.head + 1) % self.len;
    }

    /// Back to all zeros.
    pub fn clear(&mut self) {
        self.buf = [0.0; MAX_HISTORY];
        self.head = 0;
    }

    /// Value `i`, oldest first (`i = len − 1` is the newest).
    pub fn get(&self, i: usize) -> f64 {
        self.buf[(self.head + i) % self.len]
    }

    /// The newest value.
    pub fn newest(&self) -> f64 {
        self.get(self.len - 1)
    }

    /// Copies the values oldest first into `out[..len]`, divided by `scale`, as f32.
    pub fn write_scaled(&self, out: &mut [f32], scale: f64) {
        for (i, slot) in out[..self.len].iter_mut().enumerate() {
            *slot = (self.get(i) / scale) as f32;
        }
    }

    /// The values oldest first, in a stack array (only `[..len]` is meaningful).
    pub fn to_array(&self) -> [f64; MAX_HISTORY] {
        let mut out = [0.0; MAX_HISTORY];
        for (i, slot) in out[..self.len].iter_mut().enumerate() {
            *slot = self.get(i);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_last_values_oldest_first() {
        let mut h = History::new(3);
        assert_eq!(h.to_array()[..3], [0.0, 0.0, 0.0]);
        for v in 1..=5 {
            h.push(v as f64);
        }
        assert_eq!(h.to_array()[..3], [3.0, 4.0, 5.0]);
        assert_eq!(h.newest(), 5.0);
        let mut out = [0.0f32; 4];
        h.write_scaled(&mut out, 2.0);
        assert_eq!(out, [1.5, 2.0, 2.5, 0.0]);
        h.clear();
        assert_eq!(h.newest(), 0.0);
    }
}
