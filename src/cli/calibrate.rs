//! `ac3 calibrate`.

use super::{CliError, Context};

/// Arguments of `ac3 calibrate`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `ac3 calibrate`.
pub fn run(_args: &Args, _ctx: &Context) -> Result<(), CliError> {
    Err(CliError::Unimplemented("calibrate"))
}
