//! `ac3 train`.

use super::{CliError, Context};

/// Arguments of `ac3 train`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `ac3 train`.
pub fn run(_args: &Args, _ctx: &Context) -> Result<(), CliError> {
    Err(CliError::Unimplemented("train"))
}
