//! `ac3 record`: writes every sample of an instance's topics to an MCAP file until SIGINT or
//! SIGTERM (see [`crate::runtime::recording::recorder`]). Off the real-time path: the recorder
//! only subscribes, and publishers never wait for it.
//!
//! Prints what it wrote per topic when it closes the file. Exit 0 when the file was closed,
//! 1 when writing failed (disk full: the `.part` file is left), 2 on bad input.

use std::path::PathBuf;

use crate::ipc::{InstanceName, Topic, WaitMode};
use crate::runtime::recording::recorder;
use crate::runtime::{ServiceArgs, ServiceOptions};

use super::{CliError, Context};

/// Arguments of `ac3 record`.
#[derive(Debug, clap::Args)]
pub struct Args {
    /// Instance whose topics to record (default: services.toml `instance`).
    #[arg(long, value_name = "NAME")]
    pub instance: Option<InstanceName>,
    /// The MCAP file to write (written as FILE.part, renamed when closed).
    #[arg(long, value_name = "FILE.mcap")]
    pub out: PathBuf,
    /// Topics to record, comma separated (default: all eight).
    #[arg(long, value_delimiter = ',', value_parser = parse_topic,
          value_name = "plant_state,agent_action,mpc_plan,command,episode,summary")]
    pub topics: Vec<Topic>,
    /// How the instance's services wait (default: services.toml `[wait] mode`); spin
    /// endpoints do not notify, so the recorder polls every 200 µs then.
    #[arg(long, value_name = "events|spin|hybrid")]
    pub wait: Option<WaitMode>,
    /// iceoryx2 resource prefix of the instance's processes (as given to `ac3 run`).
    #[arg(long, value_name = "PREFIX")]
    pub iox_prefix: Option<String>,
}

/// A topic by the last segment of its service name.
pub fn parse_topic(s: &str) -> Result<Topic, String> {
    Topic::ALL
        .into_iter()
        .find(|t| t.suffix() == s)
        .ok_or_else(|| {
            let known: Vec<&str> = Topic::ALL.iter().map(|t| t.suffix()).collect();
            format!("unknown topic `{s}`; known: {}", known.join(", "))
        })
}

/// Runs `ac3 record`.
pub fn run(args: &Args, ctx: &Context) -> Result<(), CliError> {
    let options = ServiceOptions::resolve(&ServiceArgs {
        config: Some(ctx.config_dir.clone()),
        instance: args.instance.clone(),
        mode: None,
        wait: args.wait,
        iox_prefix: args.iox_prefix.clone(),
    })?;
    let mut topics = if args.topics.is_empty() {
        Topic::ALL.to_vec()
    } else {
        args.topics.clone()
    };
    topics.sort();
    topics.dedup();
    let stop = crate::runtime::supervision::signal::stop_flag()?;
    let report = recorder::record(&options, &topics, &args.out, stop, |part| {
        // One line when the subscribers are in place, for scripts that start a run next (and
        // may close the pipe once they have read it: the recording goes on).
        let line = format!(
            "ac3 record: recording ac3/{} to {}\n",
            options.instance,
            part.display()
        );
        if let Err(e) = super::report(&line) {
            tracing::warn!("{e}; recording goes on");
        }
    })?;
    outln!(
        "ac3 record: closed {} ({} topic(s) of ac3/{})",
        report.path.display(),
        topics.len(),
        options.instance
    )?;
    outln!("  topic              written      lost  rejected")?;
    for c in &report.topics {
        outln!(
            "  {:<16}{:>10}{:>10}{:>10}",
            c.topic.suffix(),
            c.written,
            c.lost,
            c.rejected
        )?;
    }
    if report.lost() > 0 {
        tracing::warn!(
            lost = report.lost(),
            "samples were lost (the recorder fell behind); replay needs complete episodes"
        );
    }
    Ok(())
}
