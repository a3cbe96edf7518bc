//! `ac3 eval --compare-backends`: every RTI QP of the evaluation solved again by clarabel to
//! [`REFERENCE_TOLERANCE`] on the same linearisation ([`crate::mpc::comparison`]), the largest
//! |Δu| between the plans printed and written to `backend_comparison.json`.

use std::path::Path;

use crate::episode::Setup;
use crate::mpc::comparison::{self, DU_BOUND, REFERENCE_TOLERANCE};

use super::super::{CliError, write_atomic};

/// Turns the comparison on and returns the setup with clarabel built to reach the reference
/// tolerance (`solver.sqp_qp_tolerance` lowered to it; the RTI QPs keep `qp_tolerance`, and no
/// controller of the evaluation runs SQP).
pub(super) fn enable(mut setup: Setup) -> Setup {
    let solver = &mut setup.mpc.solver;
    solver.sqp_qp_tolerance = solver.sqp_qp_tolerance.min(REFERENCE_TOLERANCE);
    comparison::enable(solver.sqp_qp_tolerance);
    setup
}

/// Prints the totals, writes them to `OUT/backend_comparison.json`, and fails if the configured
/// backend is the active set and a compared QP's plans differ by more than [`DU_BOUND`], or if
/// clarabel failed on a QP. (With `backend = "clarabel"` the figure is clarabel's RTI error at
/// `qp_tolerance`, reported, not judged.)
pub(super) fn report(setup: &Setup, out: &Path) -> Result<(), CliError> {
    let c = comparison::totals().expect("the comparison was enabled");
    let backend = setup.mpc.solver.backend.as_str();
    let json = serde_json::json!({
        "backend": backend,
        "reference_tolerance": c.tolerance,
        "compared_qps": c.compared,
        "reference_failures": c.reference_failed,
        "above_bound": c.above_bound,
        "bound": DU_BOUND,
        "max_du": c.max_du,
        "mean_du": c.mean_du,
    });
    write_atomic(
        &out.join("backend_comparison.json"),
        format!("{json:#}\n").as_bytes(),
    )?;
    eprintln!(
        "backend comparison: {} {backend} RTI QPs solved again by clarabel to {:e}: max |du| {:.2e}, mean {:.2e}, {} above {:e}, {} clarabel failures",
        c.compared, c.tolerance, c.max_du, c.mean_du, c.above_bound, DU_BOUND, c.reference_failed
    );
    let judged = setup.mpc.solver.backend == crate::mpc::QpBackendKind::ActiveSet;
    if (judged && c.above_bound > 0) || c.reference_failed > 0 {
        return Err(CliError::BackendsDiffer {
            above_bound: c.above_bound,
            bound: DU_BOUND,
            max_du: c.max_du,
            reference_failed: c.reference_failed,
        });
    }
    Ok(())
}
