//! SIGINT/SIGTERM → a stop flag (ctrlc; iceoryx2's own signal handling is disabled by
//! [`crate::ipc::IpcNode::open`]). The loops check the flag between steps, so the step in
//! progress always finishes before a service commands a safe stop and exits.

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

use crate::runtime::error::RuntimeError;

static STOP: AtomicBool = AtomicBool::new(false);
static INSTALLED: OnceLock<Result<(), String>> = OnceLock::new();

/// Installs the handler once per process and returns the flag it sets.
pub fn stop_flag() -> Result<&'static AtomicBool, RuntimeError> {
    INSTALLED
        .get_or_init(|| {
            ctrlc::set_handler(|| STOP.store(true, Ordering::Relaxed)).map_err(|e| e.to_string())
        })
        .clone()
        .map_err(|reason| RuntimeError::SignalHandler { reason })?;
    Ok(&STOP)
}

/// Whether a stop was requested.
pub fn stop_requested(flag: &AtomicBool) -> bool {
    flag.load(Ordering::Relaxed)
}
