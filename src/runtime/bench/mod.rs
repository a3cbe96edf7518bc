//! Measuring the control step: the latency harness behind `ac3 bench` ([`harness`]), the
//! pre-sized per-stage histograms filled from the messages' hop stamps ([`latency`]), and the
//! OS wake-up probe of realtime runs ([`os_probe`]).

pub mod error;
pub mod harness;
pub mod latency;
pub mod os_probe;

pub use error::BenchError;
pub use latency::StageHistograms;
