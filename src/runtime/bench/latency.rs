//! Per-stage latency histograms of a run, filled from the hop stamps of each `Command`.
//!
//! The histograms are sized once (1 ns .. 60 s, 3 significant digits) and never resize:
//! recording is a bounded, allocation-free index update, so it can sit on the plant's step.
//!
//! Besides the six stages, a realtime plant records the wall time between consecutive ticks
//! (`tick_interval`): a stall of the plant itself (a descheduled process, an overrun) shows up
//! there and in no stage, because the stages only start when a state is published.
//!
//! At the end of an episode the plant can write all seven raw histograms to one file
//! ([`StageHistograms::write_episode_file`], off the step path) for the latency harness, which
//! merges them across episodes and writes the HdrHistogram interval logs.

use std::io::{self, Read, Write};
use std::path::Path;
use std::time::Instant;

use hdrhistogram::Histogram;
use hdrhistogram::serialization::{Deserializer, Serializer, V2Serializer};

use crate::ipc::{Command, RunSummary, STAGE_COUNT, Stage};

/// Highest trackable latency, ns (values above are clamped).
pub const MAX_TRACKABLE_NS: u64 = 60_000_000_000;

/// Name of the tick-interval histogram in reports and logs.
pub const TICK_INTERVAL: &str = "tick_interval";

/// Magic first line of an episode file (the format version).
const EPISODE_FILE_MAGIC: &[u8] = b"ac3mpc-stage-histograms-v1\n";

/// Name of the file the plant writes for episode `episode_id` (`--hdr-out DIR`).
pub fn episode_file_name(episode_id: u64) -> String {
    format!("episode-{episode_id}.hdr")
}

/// An empty histogram with the harness's fixed bounds (1 ns .. 60 s, 3 significant digits).
pub fn new_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(1, MAX_TRACKABLE_NS, 3).expect("constant histogram bounds are valid")
}

/// One histogram per [`Stage`], ns, and the realtime tick interval.
#[derive(Debug, Clone)]
pub struct StageHistograms {
    stages: Vec<Histogram<u64>>,
    tick_interval: Histogram<u64>,
    last_tick: Option<Instant>,
}

impl Default for StageHistograms {
    fn default() -> Self {
        Self::new()
    }
}

impl StageHistograms {
    /// Empty histograms, fully allocated.
    pub fn new() -> Self {
        Self {
            stages: (0..STAGE_COUNT).map(|_| new_histogram()).collect(),
            tick_interval: new_histogram(),
            last_tick: None,
        }
    }

    /// Forgets every sample (keeps the memory).
    pub fn reset(&mut self) {
        self.stages.iter_mut().for_each(Histogram::reset);
        self.tick_interval.reset();
        self.last_tick = None;
    }

    /// Records the wall time since the previous tick (realtime loops; nothing on the first).
    pub fn record_tick(&mut self, now: Instant) {
        if let Some(last) = self.last_tick.replace(now) {
            let ns = now.saturating_duration_since(last).as_nanos() as u64;
            self.tick_interval.saturating_record(ns.max(1));
        }
    }

    /// The tick intervals recorded by [`StageHistograms::record_tick`], ns.
    pub fn tick_interval(&self) -> &Histogram<u64> {
        &self.tick_interval
    }

    /// Records `ns` into `stage` (the in-process harness, which has no messages).
    pub fn record(&mut self, stage: Stage, ns: u64) {
        self.stages[stage.to_wire() as usize].saturating_record(ns.max(1));
    }

    /// Adds every histogram of `other` into this one.
    pub fn add(&mut self, other: &StageHistograms) {
        for (dst, src) in self.stages.iter_mut().zip(&other.stages) {
            dst.add(src).expect("histograms share their bounds");
        }
        self.tick_interval
            .add(&other.tick_interval)
            .expect("histograms share their bounds");
    }

    /// The histogram of `stage`, mutably (coordinated-omission correction when merging).
    pub fn stage_mut(&mut self, stage: Stage) -> &mut Histogram<u64> {
        &mut self.stages[stage.to_wire() as usize]
    }

    /// Writes the six stages (in [`Stage::ALL`] order) and the tick interval as HdrHistogram V2
    /// encodings after a one-line header, atomically (a temporary file, then a rename).
    /// Allocates: call it off the step path.
    pub fn write_episode_file(&self, path: &Path) -> io::Result<()> {
        let mut bytes = EPISODE_FILE_MAGIC.to_vec();
        let mut serializer = V2Serializer::new();
        for h in self
            .stages
            .iter()
            .chain(std::iter::once(&self.tick_interval))
        {
            serializer
                .serialize(h, &mut bytes)
                .map_err(|e| io::Error::other(format!("{e:?}")))?;
        }
        let tmp = path.with_extension("hdr.tmp");
        let mut file = std::fs::File::create(&tmp)?;
        file.write_all(&bytes)?;
        file.sync_all()?;
        std::fs::rename(&tmp, path)
    }

    /// Reads a file written by [`StageHistograms::write_episode_file`].
    pub fn read_episode_file(path: &Path) -> io::Result<Self> {
        let bytes = std::fs::read(path)?;
        let body = bytes.strip_prefix(EPISODE_FILE_MAGIC).ok_or_else(|| {
            io::Error::new(
                io::ErrorKind::InvalidData,
                "not an ac3mpc stage-histogram file",
            )
        })?;
        let mut reader: &[u8] = body;
        let mut deserializer = Deserializer::new();
        let mut read = |reader: &mut &[u8]| -> io::Result<Histogram<u64>> {
            let h: Histogram<u64> = deserializer
                .deserialize(reader)
                .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, format!("{e:?}")))?;
            // Re-home into the fixed bounds, so every histogram of a run can be added.
            let mut fixed = new_histogram();
            fixed
                .add(&h)
                .map_err(|e| io::Error::new(io::ErrorKind::InvalidData, format!("{e:?}")))?;
            Ok(fixed)
        };
        let mut stages = Vec::with_capacity(STAGE_COUNT);
        for _ in 0..STAGE_COUNT {
            stages.push(read(&mut reader)?);
        }
        let tick_interval = read(&mut reader)?;
        let mut rest = Vec::new();
        reader.read_to_end(&mut rest)?;
        if !rest.is_empty() {
            return Err(io::Error::new(
                io::ErrorKind::InvalidData,
                format!("{} trailing bytes", rest.len()),
            ));
        }
        Ok(Self {
            stages,
            tick_interval,
            last_tick: None,
        })
    }

    /// Records every stage of a received command; stages without stamps (e.g. the agent's on
    /// an MPC-only step) are skipped.
    pub fn record_command(&mut self, command: &Command) {
        for stage in Stage::ALL {
            let ns = command.stage_latency_ns(*stage);
            if ns > 0 {
                self.stages[stage.to_wire() as usize].saturating_record(ns);
            }
        }
    }

    /// The histogram of `stage`.
    pub fn stage(&self, stage: Stage) -> &Histogram<u64> {
        &self.stages[stage.to_wire() as usize]
    }

    /// Writes every stage's percentiles into the summary.
    pub fn fill_summary(&self, summary: &mut RunSummary) {
        for stage in Stage::ALL {
            summary.record_latency(*stage, self.stage(*stage));
        }
    }
}

/// Most deadline-miss windows the plant keeps per episode (further misses are counted only).
pub const MAX_MISS_WINDOWS: usize = 4096;

/// Magic first line of a miss-window file (the format version).
const MISS_FILE_MAGIC: &str = "ac3mpc-miss-windows-v1";

/// Name of the miss-window file the plant writes for episode `episode_id` (`--hdr-out DIR`).
pub fn miss_file_name(episode_id: u64) -> String {
    format!("episode-{episode_id}.misses")
}

/// The CLOCK_MONOTONIC span of every deadline-missed realtime step of an episode, from the
/// tick (the state about to be published) to the plant's decision (the late command received,
/// or the budget over): the harness intersects them with its OS probe's stalls to tell the
/// machine's misses from the pipeline's. Sized at construction; [`MissWindows::push`] does not
/// allocate.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MissWindows {
    windows: Vec<[u64; 2]>,
    dropped: u64,
}

impl Default for MissWindows {
    fn default() -> Self {
        Self::new()
    }
}

impl MissWindows {
    /// Empty, with room for [`MAX_MISS_WINDOWS`].
    pub fn new() -> Self {
        Self {
            windows: Vec::with_capacity(MAX_MISS_WINDOWS),
            dropped: 0,
        }
    }

    /// Forgets every window (keeps the memory).
    pub fn clear(&mut self) {
        self.windows.clear();
        self.dropped = 0;
    }

    /// Records one missed step's span, ns.
    pub fn push(&mut self, start_ns: u64, end_ns: u64) {
        if self.windows.len() < MAX_MISS_WINDOWS {
            self.windows.push([start_ns, end_ns.max(start_ns)]);
        } else {
            self.dropped += 1;
        }
    }

    /// The windows, `[start_ns, end_ns]`, in step order.
    pub fn windows(&self) -> &[[u64; 2]] {
        &self.windows
    }

    /// Misses beyond [`MAX_MISS_WINDOWS`] (counted, no window).
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    /// Writes the windows as text (a header line, `dropped N`, one `start end` line each),
    /// atomically. Allocates: call it off the step path.
    pub fn write_file(&self, path: &Path) -> io::Result<()> {
        let mut text = format!("{MISS_FILE_MAGIC}\ndropped {}\n", self.dropped);
        for [a, b] in &self.windows {
            text += &format!("{a} {b}\n");
        }
        let tmp = path.with_extension("misses.tmp");
        std::fs::write(&tmp, text)?;
        std::fs::rename(&tmp, path)
    }

    /// Reads a file written by [`MissWindows::write_file`].
    pub fn read_file(path: &Path) -> io::Result<Self> {
        let bad = |what: &str| io::Error::new(io::ErrorKind::InvalidData, what.to_string());
        let text = std::fs::read_to_string(path)?;
        let mut lines = text.lines();
        if lines.next() != Some(MISS_FILE_MAGIC) {
            return Err(bad("not an ac3mpc miss-window file"));
        }
        let dropped = lines
            .next()
            .and_then(|l| l.strip_prefix("dropped "))
            .and_then(|n| n.parse().ok())
            .ok_or_else(|| bad("no `dropped N` line"))?;
        let mut out = Self::new();
        out.dropped = dropped;
        for line in lines {
            let mut parts = line.split(' ').map(str::parse::<u64>);
            match (parts.next(), parts.next(), parts.next()) {
                (Some(Ok(a)), Some(Ok(b)), None) if a <= b => out.windows.push([a, b]),
                _ => return Err(bad(&format!("bad window line `{line}`"))),
            }
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ipc::Hop;

    #[test]
    fn records_the_stages_a_command_has() {
        let mut h = StageHistograms::new();
        let command = Command {
            mpc_state_hop: Hop {
                publish_ns: 1_000,
                receive_ns: 3_000,
            },
            hop: Hop {
                publish_ns: 10_000,
                receive_ns: 12_000,
            },
            ..Default::default()
        };
        h.record_command(&command);
        assert_eq!(h.stage(Stage::EndToEnd).len(), 1);
        assert_eq!(h.stage(Stage::MpcToPlant).len(), 1);
        assert_eq!(h.stage(Stage::PlantToAgent).len(), 0);
        let e2e = h.stage(Stage::EndToEnd).max();
        assert!(e2e.abs_diff(11_000) <= 11, "{e2e}");
        h.reset();
        assert_eq!(h.stage(Stage::EndToEnd).len(), 0);
    }

    #[test]
    fn episode_files_round_trip_every_histogram() {
        let mut h = StageHistograms::new();
        for i in 1..=100u64 {
            h.record(Stage::EndToEnd, i * 1_000);
            h.record(Stage::MpcSolve, i * 700);
        }
        let t0 = Instant::now();
        h.record_tick(t0);
        h.record_tick(t0 + std::time::Duration::from_millis(10));
        h.record_tick(t0 + std::time::Duration::from_millis(20));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(episode_file_name(3));
        h.write_episode_file(&path).unwrap();
        let back = StageHistograms::read_episode_file(&path).unwrap();
        for stage in Stage::ALL {
            assert_eq!(back.stage(*stage), h.stage(*stage), "{stage:?}");
        }
        assert_eq!(back.tick_interval().len(), 2);
        assert_eq!(back.tick_interval(), h.tick_interval());
        let mut sum = StageHistograms::new();
        sum.add(&back);
        sum.add(&h);
        assert_eq!(sum.stage(Stage::EndToEnd).len(), 200);
        std::fs::write(&path, b"junk").unwrap();
        assert!(StageHistograms::read_episode_file(&path).is_err());
    }

    #[test]
    fn miss_windows_round_trip_and_stay_bounded() {
        let mut w = MissWindows::new();
        w.push(10, 20);
        w.push(30, 25);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join(miss_file_name(3));
        w.write_file(&path).unwrap();
        let back = MissWindows::read_file(&path).unwrap();
        assert_eq!(back, w);
        assert_eq!(back.windows(), &[[10, 20], [30, 30]]);
        std::fs::write(&path, "ac3mpc-miss-windows-v1\ndropped 0\n5 x\n").unwrap();
        assert!(MissWindows::read_file(&path).is_err());
        for i in 0..MAX_MISS_WINDOWS as u64 + 3 {
            w.push(i, i);
        }
        assert_eq!(w.windows().len(), MAX_MISS_WINDOWS);
        assert_eq!(w.dropped(), 5);
    }
}
