//! Running the services as processes: the launcher of `ac3 run` that starts the three and
//! drives episodes ([`launcher`]), systemd READY / STOPPING / watchdog notifications
//! ([`systemd`]), SIGINT / SIGTERM handling ([`signal`]) and the real-time OS settings applied at
//! each service's start ([`realtime_os`]). Their failures are [`LaunchError`]s.

pub mod error;
pub mod launcher;
pub mod realtime_os;
pub mod signal;
pub mod systemd;

pub use error::LaunchError;
