//! `ac3 bench`: the latency harness (not built yet: fails loudly).

use super::{CliError, Context};

/// Arguments of `ac3 bench`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `ac3 bench`.
pub fn run(_args: &Args, _ctx: &Context) -> Result<(), CliError> {
    Err(CliError::Unimplemented("bench"))
}
