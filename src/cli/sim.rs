//! `ac3 sim`.

use super::{CliError, Context};

/// Arguments of `ac3 sim`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `ac3 sim`.
pub fn run(_args: &Args, _ctx: &Context) -> Result<(), CliError> {
    Err(CliError::Unimplemented("sim"))
}
