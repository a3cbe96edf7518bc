//! `ac3 solve`.

use super::{CliError, Context};

/// Arguments of `ac3 solve`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `ac3 solve`.
pub fn run(_args: &Args, _ctx: &Context) -> Result<(), CliError> {
    Err(CliError::Unimplemented("solve"))
}
