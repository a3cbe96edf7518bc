//! Open-loop runs with a constant command: what `ac3 sim` and `ac3 calibrate` measure.

use serde::Serialize;

use super::{Plant, PlantCommand, VehicleState};

/// Summary of one open-loop run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OpenLoopSummary {
    pub command: f64,
    pub duration_s: f64,
    pub control_period_s: f64,
    pub initial_speed_mps: f64,
    pub final_speed_mps: f64,
    pub max_speed_mps: f64,
    pub distance_m: f64,
    /// `(final − initial speed)/duration` [m/s²].
    pub mean_accel_mps2: f64,
    /// Mean over the control steps of the four wheels' mean slip.
    pub mean_slip: f64,
    /// Mean over the control steps of the four wheels' mean sinkage [m].
    pub mean_sinkage_m: f64,
    pub final_gear: f64,
    pub control_steps: usize,
}

/// Runs `plant` from its current state with `cmd` for `duration_s` (rounded to whole control
/// periods, at least one), calling `on_step` after every control step.
pub fn run(
    plant: &mut Plant,
    cmd: PlantCommand,
    control_period_s: f64,
    duration_s: f64,
    mut on_step: impl FnMut(&VehicleState),
) -> OpenLoopSummary {
    let steps = ((duration_s / control_period_s).round() as usize).max(1);
    let start = *plant.state();
    let mut max_speed = start.speed_mps;
    let mut slip = 0.0;
    let mut sinkage = 0.0;
    for _ in 0..steps {
        let s = plant.step(&cmd, control_period_s);
        max_speed = max_speed.max(s.speed_mps);
        slip += s.mean_slip;
        sinkage += s.mean_sinkage_m;
        on_step(s);
    }
    let end = *plant.state();
    let duration = end.time_s - start.time_s;
    OpenLoopSummary {
        command: cmd.throttle_brake,
        duration_s: duration,
        control_period_s,
        initial_speed_mps: start.speed_mps,
        final_speed_mps: end.speed_mps,
        max_speed_mps: max_speed,
        distance_m: end.distance_m - start.distance_m,
        mean_accel_mps2: (end.speed_mps - start.speed_mps) / duration,
        mean_slip: slip / steps as f64,
        mean_sinkage_m: sinkage / steps as f64,
        final_gear: end.gear,
        control_steps: steps,
    }
}
