//! The one JSON shape of latency figures in `ac3 run`, `ac3 bench`, `ac3 soak` and
//! `ac3 solve --json`: `"stages": {"<stage>": {"count", "p50_us", "p90_us", "p99_us",
//! "p999_us", "max_us"}}` (schema: `docs/json.md`, `docs/latency.schema.json`).
//!
//! Microseconds rounded to 1 ns (three decimals). Stages without samples are left out.

use std::collections::BTreeMap;

use hdrhistogram::Histogram;
use serde::{Deserialize, Serialize};

use crate::ipc::{PERCENTILES, RunSummary, STAGE_COUNT, Stage};

/// Percentiles of one stage, µs.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LatencyFigures {
    /// Samples behind the figures.
    pub count: u64,
    pub p50_us: f64,
    pub p90_us: f64,
    pub p99_us: f64,
    pub p999_us: f64,
    pub max_us: f64,
}

/// Stage name → figures, as the `stages` object of every latency report.
pub type StageFigures = BTreeMap<String, LatencyFigures>;

fn us(ns: u64) -> f64 {
    (ns as f64).round() / 1000.0
}

impl LatencyFigures {
    /// From a histogram of nanoseconds; `None` when it is empty.
    pub fn from_histogram(h: &Histogram<u64>) -> Option<Self> {
        (!h.is_empty()).then(|| Self {
            count: h.len(),
            p50_us: us(h.value_at_percentile(50.0)),
            p90_us: us(h.value_at_percentile(90.0)),
            p99_us: us(h.value_at_percentile(99.0)),
            p999_us: us(h.value_at_percentile(99.9)),
            max_us: us(h.max()),
        })
    }

    /// From one row of a run summary's latency table (`latency_ns[stage]`, columns
    /// [`PERCENTILES`]) and its sample count; `None` without samples.
    pub fn from_summary_row(row: &[u64; PERCENTILES.len()], count: u64) -> Option<Self> {
        let at = |p: f64| {
            let col = PERCENTILES
                .iter()
                .position(|&q| q == p)
                .expect("a percentile the summary carries");
            us(row[col])
        };
        (count > 0).then(|| Self {
            count,
            p50_us: at(50.0),
            p90_us: at(90.0),
            p99_us: at(99.0),
            p999_us: at(99.9),
            max_us: at(100.0),
        })
    }

    /// Every stage of a run summary that has samples.
    pub fn of_summary(s: &RunSummary) -> StageFigures {
        let mut out = StageFigures::new();
        for stage in Stage::ALL {
            let row = stage.to_wire() as usize;
            debug_assert!(row < STAGE_COUNT);
            if let Some(f) = Self::from_summary_row(&s.latency_ns[row], s.latency_count[row]) {
                out.insert(stage.name().to_string(), f);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_and_summary_rows_give_the_same_shape() {
        let mut h = Histogram::<u64>::new_with_bounds(1, 10_000_000_000, 3).unwrap();
        for ns in 1..=1000u64 {
            h.record(ns * 1000).unwrap();
        }
        let f = LatencyFigures::from_histogram(&h).unwrap();
        assert_eq!(f.count, 1000);
        assert!(
            (f.p50_us - 500.0).abs() < 1.0 && (f.max_us - 1000.0).abs() < 1.0,
            "{f:?}"
        );
        let v = serde_json::to_value(f).unwrap();
        let keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
        assert_eq!(
            keys,
            ["count", "max_us", "p50_us", "p90_us", "p999_us", "p99_us"]
        );
        assert!(LatencyFigures::from_histogram(&Histogram::<u64>::new(3).unwrap()).is_none());

        let row = [1_000, 2_000, 3_000, 4_000, 5_000, 6_000];
        let f = LatencyFigures::from_summary_row(&row, 7).unwrap();
        assert_eq!(
            (f.count, f.p50_us, f.p90_us, f.p99_us, f.p999_us, f.max_us),
            (7, 1.0, 2.0, 3.0, 4.0, 6.0)
        );
        assert!(LatencyFigures::from_summary_row(&row, 0).is_none());
    }
}
