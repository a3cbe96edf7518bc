//! `ac3 eval`.

use super::{CliError, Context};

/// Arguments of `ac3 eval`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `ac3 eval`.
pub fn run(_args: &Args, _ctx: &Context) -> Result<(), CliError> {
    Err(CliError::Unimplemented("eval"))
}
