//! `ac3 soak`: a long realtime run on the services (not built yet: fails loudly).

use super::{CliError, Context};

/// Arguments of `ac3 soak`.
#[derive(Debug, clap::Args)]
pub struct Args {}

/// Runs `ac3 soak`.
pub fn run(_args: &Args, _ctx: &Context) -> Result<(), CliError> {
    Err(CliError::Unimplemented("soak"))
}
