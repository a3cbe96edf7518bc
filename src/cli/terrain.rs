//! `ac3 terrain`.

use super::{CliError, Context};

/// Arguments of `ac3 terrain`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `ac3 terrain`.
pub fn run(_args: &Args, _ctx: &Context) -> Result<(), CliError> {
    Err(CliError::Unimplemented("terrain"))
}
