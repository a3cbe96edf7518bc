//! Typed `configs/mpc.toml`: horizon, discretisation, nominal model, weights, bounds and solver
//! settings, with documented defaults and SI-unit bounds.
//!
//! Every field has a default (the values shipped in `configs/mpc.toml`), so a file may set only
//! what it changes; every value is validated with the bound named in the error.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::config::{self, Check, ConfigError, Validate};
use crate::vehicle::{BicycleParams, NU, NX};

/// Which algorithm a control step runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum SolveMode {
    /// Real-time iteration: one Gauss–Newton QP per control step, split into a preparation
    /// and a feedback phase. The default, because its work per step is bounded and small.
    #[default]
    Rti,
    /// Sequential quadratic programming to convergence (verification and offline use).
    Sqp,
}

/// Which QP the Gauss–Newton step is formulated as. Both have the same solution (tested); they
/// differ in size and therefore in solve time.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Formulation {
    /// Every state, input and slack of every stage is a variable; the dynamics are equality
    /// rows (N = 20: 186 variables, 326 rows). The reference formulation, whose data the
    /// tests compare entry by entry with finite differences of the NLP.
    Sparse,
    /// The inputs, x_0, a_rl and (when unweighted) s_x are eliminated exactly: speeds and
    /// steering angles replace the inputs, s_y and yaw keep sparse dynamics rows (N = 20: 100
    /// variables, 240 rows). The default: measured about 1.7× faster feedback (docs/mpc.md).
    #[default]
    Condensed,
}

/// Which QP solver runs the RTI feedback. SQP always uses clarabel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum QpBackendKind {
    /// The dual active-set solver on the fully condensed QP, hot-started from the shifted
    /// working set ([`crate::mpc::backend::ActiveSetBackend`]); clarabel solves a QP it does
    /// not finish. The default: it solves the RTI QP an order of magnitude faster than
    /// clarabel, to the same plan (docs/mpc.md).
    #[default]
    ActiveSet,
    /// The interior-point solver clarabel on the configured formulation (the reference).
    Clarabel,
}

impl QpBackendKind {
    /// The name in `mpc.toml`.
    pub fn as_str(&self) -> &'static str {
        match self {
            QpBackendKind::ActiveSet => "active_set",
            QpBackendKind::Clarabel => "clarabel",
        }
    }
}

/// Box constraints of the OCP (paper eq. 4b–4f).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Bounds {
    /// `[lo, hi]` of the MPC's longitudinal command (unit command). Hard. Default `[-1, 1]`, the
    /// full actuation range: the MPC is the primary controller.
    pub a_mpc: [f64; 2],
    /// `[lo, hi]` of the steering rate ω (rad/s). Hard. Default `[-0.6, 0.6]`.
    pub omega: [f64; 2],
    /// `[lo, hi]` of the steering angle δ (rad). Soft (slack). Default `[-0.6, 0.6]`.
    pub delta: [f64; 2],
    /// `[lo, hi]` of the lateral acceleration `v²·tan(δ)/L` (m/s²). Soft. Default `[-4, 4]`.
    pub lat_accel: [f64; 2],
    /// Lower bound of the speed (m/s). Soft. Default 0: the vehicle does not reverse.
    pub v_min: f64,
}

impl Default for Bounds {
    fn default() -> Self {
        Self {
            a_mpc: [-1.0, 1.0],
            omega: [-0.6, 0.6],
            delta: [-0.6, 0.6],
            lat_accel: [-4.0, 4.0],
            v_min: 0.0,
        }
    }
}

/// Settings of the SQP/RTI iteration and of the clarabel QP solver.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SolverSettings {
    /// `rti` (default) or `sqp`.
    pub mode: SolveMode,
    /// `condensed` (default) or `sparse`: the QP the step is solved as.
    pub formulation: Formulation,
    /// `active_set` (default) or `clarabel`: the QP solver of the RTI feedback (SQP always
    /// uses clarabel).
    pub backend: QpBackendKind,
    /// Iteration cap (working-set changes) of the active-set backend per feedback; a QP that
    /// reaches it is solved by clarabel instead (counted). Default 100.
    pub active_set_max_iterations: u32,
    /// Primal feasibility tolerance of the active-set backend (distance to a row scaled to
    /// unit norm). Default 1e-10.
    pub active_set_tolerance: f64,
    /// ε of the `½εσ²` the active-set backend adds on every slack (it needs a strictly convex
    /// QP; exact wherever no slack is active, docs/mpc.md). Default 1e-4: the dual's
    /// conditioning grows as 1/ε (measured: primal residuals ~1e-6 at ε = 1e-6, ~1e-8 at
    /// 1e-4).
    pub active_set_slack_hessian: f64,
    /// SQP iteration cap (`sqp` mode). Default 20.
    pub max_sqp_iterations: u32,
    /// SQP stops when the ∞-norm of the step in (x, u) is below this. Default 1e-8.
    pub sqp_step_tolerance: f64,
    /// Interior-point iteration cap of the QP of an RTI step: bounds the work of one feedback
    /// phase. A QP stopped at the cap whose iterate meets `reduced_qp_tolerance` is used as the
    /// plan (status `solved_inaccurate`); otherwise the step falls back to the shifted plan.
    /// Default 13: about 1.6× the median work (8 iterations); measured in `ac3 eval` (all
    /// scenarios and controllers) 22 of 12 477 QPs stop there, all usable, and the averages are
    /// those of the uncapped solver to 1e-4 (docs/mpc.md).
    pub max_qp_iterations: u32,
    /// Interior-point iteration cap of every QP of an SQP solve (verification and offline use,
    /// where converging matters more than bounded work). Default 50.
    pub sqp_max_qp_iterations: u32,
    /// Convergence tolerance of the QP of an RTI step: clarabel's test (κ/τ ≤ 1, the gap
    /// absolute or relative and the relative primal and dual residuals below it). Default 1e-7:
    /// loose enough to save interior-point iterations, tight enough that the controls are exact
    /// to far below actuator resolution (a_mpc[0] within 1.5e-5 of a tolerance-1e-8 solve).
    pub qp_tolerance: f64,
    /// The same tolerance for every QP of an SQP solve (verification and offline use, where
    /// the answer is compared with the NLP's optimum). Default 1e-10: the SQP plan's inputs are
    /// then within 2e-8 of a tight IPOPT solve of the same OCP on the example problems, where
    /// they were 3e-5 – 2e-4 off with the RTI tolerance 1e-7 (`benches/casadi_ipopt.py`,
    /// docs/mpc.md).
    pub sqp_qp_tolerance: f64,
    /// The reduced tolerance (clarabel's `reduced_tol_gap_abs` / `reduced_tol_gap_rel` /
    /// `reduced_tol_feas`) a QP stopped at its iteration cap must meet to be used: the gap
    /// (absolute or relative) and the relative primal and dual residuals below it. Must not be
    /// below `qp_tolerance` or `sqp_qp_tolerance`. Default 1e-3: the capped iterates then move
    /// a_mpc[0] by at most 1.3e-4 (unit command) from a tolerance-1e-8 solve (measured,
    /// docs/mpc.md); clarabel's own default (5e-5 gap, 1e-4 residuals) rejected capped iterates
    /// with a relative gap of 1–2e-4 and residuals of 1e-6, which then fell back to the shifted
    /// plan.
    pub reduced_qp_tolerance: f64,
    /// Wall-clock budget of one solve (s): clarabel's `time_limit` per QP and the limit of a
    /// whole SQP solve. Default 0.02 s, a fifth of the 0.1 s control period.
    pub time_budget_s: f64,
    /// Cap on clarabel's iterative refinement steps per KKT solve; 0 disables refinement.
    /// Each step costs about one extra triangular solve. Default 0: measured about 40 % faster
    /// feedback with the same control accuracy (see docs/mpc.md).
    pub qp_refinement_steps: u32,
    /// Ruiz equilibration of the QP data (computed once at construction, reused by every data
    /// update). Default true: measured fewer interior-point iterations (see docs/mpc.md).
    pub equilibrate: bool,
    /// Speed (m/s) of the straight-driving operating point the QP is built on at construction,
    /// which fixes the equilibration scaling for the controller's life. Default 5.
    pub scaling_speed_mps: f64,
}

impl Default for SolverSettings {
    fn default() -> Self {
        Self {
            mode: SolveMode::Rti,
            formulation: Formulation::Condensed,
            backend: QpBackendKind::ActiveSet,
            active_set_max_iterations: 100,
            active_set_tolerance: 1e-10,
            active_set_slack_hessian: 1e-4,
            max_sqp_iterations: 20,
            sqp_step_tolerance: 1e-8,
            max_qp_iterations: 13,
            sqp_max_qp_iterations: 50,
            qp_tolerance: 1e-7,
            sqp_qp_tolerance: 1e-10,
            reduced_qp_tolerance: 1e-3,
            time_budget_s: 0.02,
            qp_refinement_steps: 0,
            equilibrate: true,
            scaling_speed_mps: 5.0,
        }
    }
}

/// The whole of `configs/mpc.toml`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MpcSettings {
    /// Prediction horizon N (stages). Default 20.
    pub horizon: usize,
    /// Control period and shooting interval Ts (s). Default 0.1.
    pub ts_s: f64,
    /// RK4 sub-intervals per shooting interval. Default 2.
    pub substeps: usize,
    /// Wheelbase L of the nominal model (m). Default 2.715 (Polaris MRZR class).
    pub wheelbase_m: f64,
    /// Rear axle to centre of gravity L_r (m). Default 1.075.
    pub rear_axle_to_cg_m: f64,
    /// a_gain (m/s² per unit command) in `v̇ = a_gain·(a_mpc − a_rl)`. Default 4.0325, the value `ac3
    /// calibrate` fits for the shipped vehicle; it fits it from plant runs on rigid ground (T0).
    pub accel_gain: f64,
    /// Diagonal of Q, stage state weight, order `[s_x, s_y, yaw, delta, v, a_rl]`.
    pub q: [f64; NX],
    /// Diagonal of R, input weight, order `[a_mpc, omega]`. Must be > 0 (R ≻ 0).
    pub r: [f64; NU],
    /// Diagonal of P, terminal state weight.
    pub p: [f64; NX],
    /// Exact L1 penalty ρ per unit of slack on the soft state constraints. Exact while it
    /// exceeds the soft constraints' multipliers (per stage, summed; `Solution::
    /// max_soft_multiplier`), measured at most 4.3e-5 in the benchmark's closed loop and in
    /// `ac3 eval`. Default 1e3 (1e4 took 1.5 more interior-point iterations per QP for the
    /// same trajectories, docs/mpc.md).
    pub slack_penalty: f64,
    /// Constraint bounds.
    pub bounds: Bounds,
    /// Solver settings.
    pub solver: SolverSettings,
}

impl Default for MpcSettings {
    fn default() -> Self {
        Self {
            horizon: 20,
            ts_s: 0.1,
            substeps: 2,
            wheelbase_m: 2.715,
            rear_axle_to_cg_m: 1.075,
            accel_gain: 4.0325,
            q: [0.0, 1.0, 1.0, 0.0, 10.0, 0.0],
            r: [1.0, 1.0],
            p: [0.0, 1.0, 1.0, 0.0, 10.0, 0.0],
            slack_penalty: 1e3,
            bounds: Bounds::default(),
            solver: SolverSettings::default(),
        }
    }
}

impl MpcSettings {
    /// Reads and validates an `mpc.toml` (or `.json`) file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        config::load_file(path)
    }

    /// A builder starting from the documented defaults.
    pub fn builder() -> MpcSettingsBuilder {
        MpcSettingsBuilder {
            settings: Self::default(),
        }
    }

    /// The nominal model parameters.
    pub fn bicycle(&self) -> BicycleParams {
        BicycleParams {
            wheelbase_m: self.wheelbase_m,
            rear_axle_to_cg_m: self.rear_axle_to_cg_m,
            accel_gain: self.accel_gain,
        }
    }

    /// Validates against the bounds, labelling errors with `file`.
    pub fn check(&self, file: &Path) -> Result<(), ConfigError> {
        self.validate(&Check::new(file))
    }
}

impl Validate for MpcSettings {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.int_range("horizon", self.horizon as i64, 1, 200)?;
        check.range("ts_s", self.ts_s, 1e-3, 1.0)?;
        check.int_range("substeps", self.substeps as i64, 1, 50)?;
        check.range("wheelbase_m", self.wheelbase_m, 0.5, 10.0)?;
        check.range(
            "rear_axle_to_cg_m",
            self.rear_axle_to_cg_m,
            0.0,
            self.wheelbase_m,
        )?;
        check.range("accel_gain", self.accel_gain, 0.01, 50.0)?;
        for (i, w) in self.q.iter().enumerate() {
            check.range(&format!("q[{i}]"), *w, 0.0, 1e6)?;
        }
        for (i, w) in self.r.iter().enumerate() {
            check.range(&format!("r[{i}]"), *w, 1e-6, 1e6)?;
        }
        for (i, w) in self.p.iter().enumerate() {
            check.range(&format!("p[{i}]"), *w, 0.0, 1e6)?;
        }
        check.range("slack_penalty", self.slack_penalty, 1e-3, 1e8)?;
        self.bounds.validate(&check.nested("bounds"))?;
        self.solver.validate(&check.nested("solver"))
    }
}

fn check_pair(
    check: &Check<'_>,
    field: &str,
    b: [f64; 2],
    lo: f64,
    hi: f64,
) -> Result<(), ConfigError> {
    check.range(&format!("{field}[0]"), b[0], lo, hi)?;
    check.range(&format!("{field}[1]"), b[1], lo, hi)?;
    check.ordered(field, b[0], b[1])
}

impl Validate for Bounds {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check_pair(check, "a_mpc", self.a_mpc, -1.0, 1.0)?;
        check_pair(check, "omega", self.omega, -10.0, 10.0)?;
        check_pair(check, "delta", self.delta, -1.4, 1.4)?;
        check_pair(check, "lat_accel", self.lat_accel, -50.0, 50.0)?;
        check.range("v_min", self.v_min, 0.0, 50.0)
    }
}

impl Validate for SolverSettings {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        check.int_range(
            "max_sqp_iterations",
            self.max_sqp_iterations as i64,
            1,
            1000,
        )?;
        check.range("sqp_step_tolerance", self.sqp_step_tolerance, 1e-14, 1.0)?;
        check.int_range(
            "active_set_max_iterations",
            self.active_set_max_iterations as i64,
            1,
            100_000,
        )?;
        check.range(
            "active_set_tolerance",
            self.active_set_tolerance,
            1e-14,
            1e-3,
        )?;
        check.range(
            "active_set_slack_hessian",
            self.active_set_slack_hessian,
            1e-12,
            1.0,
        )?;
        check.int_range("max_qp_iterations", self.max_qp_iterations as i64, 1, 1000)?;
        check.int_range(
            "sqp_max_qp_iterations",
            self.sqp_max_qp_iterations as i64,
            1,
            1000,
        )?;
        check.range("qp_tolerance", self.qp_tolerance, 1e-12, 1e-2)?;
        check.range("sqp_qp_tolerance", self.sqp_qp_tolerance, 1e-12, 1e-2)?;
        check.range(
            "reduced_qp_tolerance",
            self.reduced_qp_tolerance,
            self.qp_tolerance.max(self.sqp_qp_tolerance),
            1e-1,
        )?;
        check.range("time_budget_s", self.time_budget_s, 1e-5, 10.0)?;
        check.int_range(
            "qp_refinement_steps",
            self.qp_refinement_steps as i64,
            0,
            50,
        )?;
        // Same speed range as `bounds.v_min`; NaN here would poison the QP scaling.
        check.range("scaling_speed_mps", self.scaling_speed_mps, 0.0, 50.0)
    }
}

/// Builds [`MpcSettings`] from the documented defaults; `build` validates.
#[derive(Debug, Clone)]
pub struct MpcSettingsBuilder {
    settings: MpcSettings,
}

macro_rules! setter {
    ($(#[$doc:meta] $name:ident : $ty:ty),* $(,)?) => {
        $(#[$doc] pub fn $name(mut self, value: $ty) -> Self { self.settings.$name = value; self })*
    };
}

impl MpcSettingsBuilder {
    setter! {
        /// Prediction horizon N.
        horizon: usize,
        /// Shooting interval (s).
        ts_s: f64,
        /// RK4 sub-intervals per shooting interval.
        substeps: usize,
        /// Wheelbase (m).
        wheelbase_m: f64,
        /// Rear axle to centre of gravity (m).
        rear_axle_to_cg_m: f64,
        /// Longitudinal gain (m/s² per unit command).
        accel_gain: f64,
        /// Stage state weights.
        q: [f64; NX],
        /// Input weights.
        r: [f64; NU],
        /// Terminal state weights.
        p: [f64; NX],
        /// Exact L1 slack penalty.
        slack_penalty: f64,
        /// Constraint bounds.
        bounds: Bounds,
        /// Solver settings.
        solver: SolverSettings,
    }

    /// Sets the solve mode.
    pub fn mode(mut self, mode: SolveMode) -> Self {
        self.settings.solver.mode = mode;
        self
    }

    /// Sets the QP formulation.
    pub fn formulation(mut self, formulation: Formulation) -> Self {
        self.settings.solver.formulation = formulation;
        self
    }

    /// Sets the RTI QP backend.
    pub fn backend(mut self, backend: QpBackendKind) -> Self {
        self.settings.solver.backend = backend;
        self
    }

    /// Validates and returns the settings.
    pub fn build(self) -> Result<MpcSettings, ConfigError> {
        self.settings.check(Path::new("(MpcSettings builder)"))?;
        Ok(self.settings)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Format, parse_str};

    #[test]
    fn defaults_are_valid() {
        MpcSettings::builder().build().unwrap();
    }

    #[test]
    fn shipped_file_equals_documented_defaults() {
        let path = Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/configs/mpc.toml"));
        assert_eq!(MpcSettings::load(path).unwrap(), MpcSettings::default());
    }

    #[test]
    fn non_finite_scaling_speed_is_refused() {
        // Regression: `solver.scaling_speed_mps` was not validated, so `nan` was accepted.
        for v in ["nan", "inf", "-1.0"] {
            let e = parse_str::<MpcSettings>(
                &format!("[solver]\nscaling_speed_mps = {v}\n"),
                Path::new("mpc.toml"),
                Format::Toml,
            )
            .unwrap_err()
            .to_string();
            assert!(
                e.starts_with("mpc.toml: solver.scaling_speed_mps = "),
                "{e}"
            );
        }
    }

    #[test]
    fn bad_values_name_field_and_bound() {
        let e = parse_str::<MpcSettings>("horizon = 0\n", Path::new("mpc.toml"), Format::Toml)
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "mpc.toml: horizon = 0 is out of range: must be in [1, 200]"
        );
        let e = parse_str::<MpcSettings>(
            "[bounds]\nomega = [0.5, -0.5]\n",
            Path::new("mpc.toml"),
            Format::Toml,
        )
        .unwrap_err()
        .to_string();
        assert!(e.starts_with("mpc.toml: bounds.omega:"), "{e}");
        let e = parse_str::<MpcSettings>("r = [1.0, 0.0]\n", Path::new("mpc.toml"), Format::Toml)
            .unwrap_err()
            .to_string();
        assert!(e.starts_with("mpc.toml: r[1] = 0"), "{e}");
        let e =
            parse_str::<MpcSettings>("[solver]\nmode = \"ipopt\"\n", Path::new("m"), Format::Toml)
                .unwrap_err()
                .to_string();
        assert!(e.starts_with("m: solver.mode:"), "{e}");
    }
}
