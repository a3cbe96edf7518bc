//! `ac3-bridge`: forwards topics of one instance between this host's iceoryx2 domain and
//! Zenoh (see docs/deployment.md, "Two hosts"). A thin main over [`ac3mpc::bridge::run_bridge`].

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Parser;

use ac3mpc::ipc::{InstanceName, WaitMode};
use ac3mpc::runtime::{ServiceArgs, ServiceOptions};

/// The bridge of ac3mpc between hosts, over Zenoh (see docs/deployment.md).
#[derive(Debug, Parser)]
#[command(name = "ac3-bridge", version, about)]
struct Args {
    /// Directory of config files (default: $AC3_CONFIG_DIR, else ./configs, else the shipped ones).
    #[arg(long, value_name = "DIR")]
    config: Option<PathBuf>,
    /// Instance name: topics ac3/<instance>/... (default: services.toml `instance`).
    #[arg(long, value_name = "NAME")]
    instance: Option<InstanceName>,
    /// How to wait on local topics and whether imports notify (default: services.toml
    /// `[wait] mode`; must match the local services).
    #[arg(long, value_name = "events|spin|hybrid")]
    wait: Option<WaitMode>,
    /// iceoryx2 resource prefix of the local domain (default: iceoryx2's `iox2_`).
    #[arg(long, value_name = "PREFIX")]
    iox_prefix: Option<String>,
    /// The bridge's settings (default: <config>/bridge.toml).
    #[arg(long, value_name = "FILE")]
    settings: Option<PathBuf>,
}

fn main() -> ExitCode {
    let args = Args::parse();
    let service = ServiceArgs {
        config: args.config.clone(),
        instance: args.instance.clone(),
        mode: None,
        wait: args.wait,
        iox_prefix: args.iox_prefix.clone(),
    };
    let result = ServiceOptions::resolve(&service).and_then(|opts| {
        let settings = args
            .settings
            .clone()
            .unwrap_or_else(|| opts.config_dir.join("bridge.toml"));
        ac3mpc::bridge::run_bridge(&opts, &settings)
    });
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("ac3-bridge: error: {e}");
            ExitCode::from(e.exit_code())
        }
    }
}
