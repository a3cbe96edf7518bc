//! Real-time OS settings of a service process: CPU affinity, SCHED_FIFO priority, mlockall,
//! and a CPU wake-up latency request (PM QoS).
//!
//! Each service applies its `[realtime_os.<service>]` table of `services.toml` once at start,
//! before its loop runs, from the thread that then runs the loop (threads created afterwards,
//! e.g. candle's, inherit affinity and scheduling policy). Every setting is off by default: on a
//! shared development machine pinning and real-time priorities do more harm than good, and in
//! containers they are usually not permitted.
//!
//! A setting that the OS refuses (no `CAP_SYS_NICE` for SCHED_FIFO, an `RLIMIT_MEMLOCK` too
//! small for mlockall, a CPU that is not online, no write access to `/dev/cpu_dma_latency`) is
//! not an error: the service prints one
//! warning line naming the setting and the reason and runs on without it, so the same config
//! works on the HIL bench (permitted) and in CI (not permitted).
//!
//! Caution: SCHED_FIFO combined with `wait.mode = "spin"` on cores shared with other work can
//! starve everything else on those cores (the kernel's RT throttling, 95 % by default, is the
//! only brake). Pin spinning real-time services to isolated cores.

use std::fmt;
use std::fs::File;
use std::io::{Read, Write};
use std::sync::Mutex;

use crate::runtime::settings::ServiceOsSettings;

/// Highest CPU index accepted (the size of the kernel's `cpu_set_t`, minus one).
pub const MAX_CPU_INDEX: usize = libc::CPU_SETSIZE as usize - 1;

/// Highest SCHED_FIFO priority on Linux.
pub const MAX_FIFO_PRIORITY: u32 = 99;

/// Largest CPU wake-up latency request accepted, µs (the kernel takes up to 2^31 − 1; beyond a
/// second a request means nothing).
pub const MAX_CPU_WAKEUP_LATENCY_US: u32 = 1_000_000;

/// The kernel's PM QoS interface for the CPU wake-up latency: a request lives as long as the
/// file stays open.
pub const CPU_DMA_LATENCY_PATH: &str = "/dev/cpu_dma_latency";

/// The open request of this process (kept until it exits; a later request rewrites it).
static CPU_LATENCY_REQUEST: Mutex<Option<File>> = Mutex::new(None);

/// What happened to one setting.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// Not requested (the default).
    Off,
    /// Applied.
    Applied,
    /// Requested, refused by the OS; the reason (errno text).
    Refused(String),
}

impl Outcome {
    fn from_rc(rc: libc::c_int) -> Self {
        if rc == 0 {
            Outcome::Applied
        } else {
            Outcome::Refused(std::io::Error::last_os_error().to_string())
        }
    }
}

/// The outcome of [`apply`] for each setting.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Applied {
    pub cpu_affinity: Outcome,
    pub sched_fifo: Outcome,
    pub mlockall: Outcome,
    pub cpu_wakeup_latency: Outcome,
}

impl Applied {
    /// One warning line per refused setting, prefixed with the service name.
    pub fn warnings(&self, service: &str, settings: &ServiceOsSettings) -> Vec<String> {
        let mut out = Vec::new();
        if let Outcome::Refused(why) = &self.cpu_affinity {
            out.push(format!(
                "{service}: warning: cpu_affinity {} not applied ({why}); running on any CPU",
                CpuList(&settings.cpu_affinity)
            ));
        }
        if let Outcome::Refused(why) = &self.sched_fifo {
            out.push(format!(
                "{service}: warning: SCHED_FIFO priority {} not permitted ({why}); running with \
                 the normal scheduler",
                settings.sched_fifo_priority
            ));
        }
        if let Outcome::Refused(why) = &self.mlockall {
            out.push(format!(
                "{service}: warning: mlockall not permitted ({why}); memory may be paged"
            ));
        }
        if let (Outcome::Refused(why), Some(us)) =
            (&self.cpu_wakeup_latency, settings.cpu_wakeup_latency_us)
        {
            out.push(format!(
                "{service}: warning: cpu_wakeup_latency_us {us} not applied ({why}); idle CPUs \
                 may wake slowly"
            ));
        }
        out
    }
}

struct CpuList<'a>(&'a [usize]);

impl fmt::Display for CpuList<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[")?;
        for (i, cpu) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str(", ")?;
            }
            write!(f, "{cpu}")?;
        }
        f.write_str("]")
    }
}

/// Applies `settings` to the calling thread (affinity, scheduler) and the process (mlockall)
/// and returns what happened, without printing.
pub fn apply(settings: &ServiceOsSettings) -> Applied {
    Applied {
        cpu_affinity: set_affinity(&settings.cpu_affinity),
        sched_fifo: set_fifo(settings.sched_fifo_priority),
        mlockall: if settings.mlockall {
            // SAFETY: mlockall has no memory-safety preconditions.
            Outcome::from_rc(unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) })
        } else {
            Outcome::Off
        },
        cpu_wakeup_latency: match settings.cpu_wakeup_latency_us {
            Some(us) => request_cpu_wakeup_latency(us),
            None => Outcome::Off,
        },
    }
}

/// Holds a PM QoS request of `us` µs on [`CPU_DMA_LATENCY_PATH`] until the process exits (a
/// second call replaces the value). The kernel applies the smallest request of all processes.
fn request_cpu_wakeup_latency(us: u32) -> Outcome {
    let value = us.min(MAX_CPU_WAKEUP_LATENCY_US) as i32;
    let mut held = CPU_LATENCY_REQUEST
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if held.is_none() {
        match File::options().write(true).open(CPU_DMA_LATENCY_PATH) {
            Ok(file) => *held = Some(file),
            Err(e) => return Outcome::Refused(format!("{CPU_DMA_LATENCY_PATH}: {e}")),
        }
    }
    let file = held.as_mut().expect("opened above");
    // The interface takes the value as a binary 32-bit integer.
    match file.write_all(&value.to_ne_bytes()) {
        Ok(()) => Outcome::Applied,
        Err(e) => {
            *held = None;
            Outcome::Refused(format!("{CPU_DMA_LATENCY_PATH}: {e}"))
        }
    }
}

/// The machine's effective CPU wake-up latency bound, µs (the smallest request of every
/// process, or the kernel's default), read from [`CPU_DMA_LATENCY_PATH`]; `None` where it
/// cannot be read.
pub fn effective_cpu_wakeup_latency_us() -> Option<i32> {
    let mut bytes = [0u8; 4];
    File::open(CPU_DMA_LATENCY_PATH)
        .and_then(|mut f| f.read_exact(&mut bytes))
        .ok()?;
    Some(i32::from_ne_bytes(bytes))
}

/// [`apply`], then one warning line on stderr per refused setting. The services call this once
/// at start.
pub fn apply_for_service(service: &str, settings: &ServiceOsSettings) -> Applied {
    let applied = apply(settings);
    for line in applied.warnings(service, settings) {
        tracing::warn!("{line}");
    }
    applied
}

fn set_affinity(cpus: &[usize]) -> Outcome {
    if cpus.is_empty() {
        return Outcome::Off;
    }
    // SAFETY: cpu_set_t is a plain bit set; all-zero is the empty set.
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for &cpu in cpus {
        if cpu > MAX_CPU_INDEX {
            return Outcome::Refused(format!("CPU {cpu} exceeds {MAX_CPU_INDEX}"));
        }
        // SAFETY: cpu < CPU_SETSIZE, checked above.
        unsafe { libc::CPU_SET(cpu, &mut set) };
    }
    // SAFETY: `set` is a valid cpu_set_t of the size passed; pid 0 is the calling thread.
    Outcome::from_rc(unsafe {
        libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set)
    })
}

fn set_fifo(priority: u32) -> Outcome {
    if priority == 0 {
        return Outcome::Off;
    }
    let param = libc::sched_param {
        sched_priority: priority.min(MAX_FIFO_PRIORITY) as libc::c_int,
    };
    // SAFETY: `param` is a valid sched_param; pid 0 is the calling thread.
    Outcome::from_rc(unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_change_nothing() {
        let applied = apply(&ServiceOsSettings::default());
        assert_eq!(applied.cpu_affinity, Outcome::Off);
        assert_eq!(applied.sched_fifo, Outcome::Off);
        assert_eq!(applied.mlockall, Outcome::Off);
        assert_eq!(applied.cpu_wakeup_latency, Outcome::Off);
        assert!(
            applied
                .warnings("ac3-plant", &ServiceOsSettings::default())
                .is_empty()
        );
    }

    #[test]
    fn pinning_to_the_cpus_already_allowed_succeeds() {
        // Pin a scratch thread to every CPU it may already use: always permitted, and the
        // test process's own threads are untouched.
        std::thread::spawn(|| {
            // SAFETY: zeroed cpu_set_t, then filled by the kernel.
            let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
            let rc = unsafe {
                libc::sched_getaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &mut set)
            };
            assert_eq!(rc, 0);
            let cpus: Vec<usize> = (0..=MAX_CPU_INDEX)
                .filter(|&c| unsafe { libc::CPU_ISSET(c, &set) })
                .collect();
            let settings = ServiceOsSettings {
                cpu_affinity: cpus,
                ..Default::default()
            };
            assert_eq!(apply(&settings).cpu_affinity, Outcome::Applied);
        })
        .join()
        .unwrap();
    }

    #[test]
    fn a_cpu_that_is_not_online_is_refused_not_fatal() {
        std::thread::spawn(|| {
            let settings = ServiceOsSettings {
                cpu_affinity: vec![MAX_CPU_INDEX],
                ..Default::default()
            };
            let applied = apply(&settings);
            assert!(
                matches!(applied.cpu_affinity, Outcome::Refused(_)),
                "{applied:?}"
            );
            let w = applied.warnings("ac3-agent", &settings);
            assert_eq!(w.len(), 1);
            assert!(w[0].starts_with("ac3-agent: warning: cpu_affinity [1023] not applied"));
        })
        .join()
        .unwrap();
    }

    #[test]
    fn a_refusal_is_one_warning_line_naming_the_setting() {
        let settings = ServiceOsSettings {
            cpu_affinity: vec![0, 1],
            sched_fifo_priority: 50,
            mlockall: true,
            cpu_wakeup_latency_us: Some(0),
        };
        let applied = Applied {
            cpu_affinity: Outcome::Refused("Invalid argument (os error 22)".into()),
            sched_fifo: Outcome::Refused("Operation not permitted (os error 1)".into()),
            mlockall: Outcome::Applied,
            cpu_wakeup_latency: Outcome::Refused(
                "/dev/cpu_dma_latency: Permission denied (os error 13)".into(),
            ),
        };
        let w = applied.warnings("ac3-mpc", &settings);
        assert_eq!(w.len(), 3);
        assert_eq!(
            w[2],
            "ac3-mpc: warning: cpu_wakeup_latency_us 0 not applied (/dev/cpu_dma_latency: \
             Permission denied (os error 13)); idle CPUs may wake slowly"
        );
        assert_eq!(
            w[0],
            "ac3-mpc: warning: cpu_affinity [0, 1] not applied (Invalid argument (os error 22)); \
             running on any CPU"
        );
        assert!(w[1].starts_with("ac3-mpc: warning: SCHED_FIFO priority 50 not permitted"));
        assert!(w.iter().all(|l| !l.contains('\n')));
    }

    #[test]
    fn a_cpu_wakeup_latency_request_is_held_or_refused_with_a_reason() {
        let settings = ServiceOsSettings {
            cpu_wakeup_latency_us: Some(7),
            ..Default::default()
        };
        match apply(&settings).cpu_wakeup_latency {
            // Held: the kernel's effective bound is at most the request while this process
            // lives (another process may hold a smaller one).
            Outcome::Applied => {
                let effective = effective_cpu_wakeup_latency_us().expect("readable once written");
                assert!(
                    (0..=7).contains(&effective),
                    "effective bound {effective} µs"
                );
            }
            Outcome::Refused(why) => assert!(why.starts_with(CPU_DMA_LATENCY_PATH), "{why}"),
            Outcome::Off => panic!("a requested setting is never Off"),
        }
    }
}
