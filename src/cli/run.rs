//! `ac3 run`.

use super::{CliError, Context};

/// Arguments of `ac3 run`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `ac3 run`.
pub fn run(_args: &Args, _ctx: &Context) -> Result<(), CliError> {
    Err(CliError::Unimplemented("run"))
}
