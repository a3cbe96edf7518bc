//! What each learnt controller observes (the agent's side of Algorithm 1).
//!
//! The layouts, oldest history value first:
//! - AC: `[v, v_ref, e, a, e history (h_e), action history (h_a)]`
//! - AC²MPC: `[v, v_ref, e history (h_e), MPC command history (h_m), action history (h_a)]`
//! - AC³MPC: `[v, v_ref, e, a_rl, MPC command history (k), predicted MPC commands û_mpc,i+1..i+k,
//!   action history (h_a)]` — the augmented state plus the cooperative information (the
//!   paper's layout). Shipped (not in the paper): without v and v_ref (`observe_speeds =
//!   false`), with d̂ (`observe_disturbance = true`), the disturbance observer's estimate
//!   of the MPC's model error (`control::disturbance_observer`, the `[mpc_dob]` settings),
//!   which the agent runs itself on the measured speed and the applied command, and with the
//!   measured acceleration a last (`observe_accel = true`).
//!
//! with v the measured speed, e = v − v_ref, a the measured acceleration; speeds are divided by
//! `speed_scale_mps`, accelerations by `accel_scale_mps2`, commands are unscaled.
//! The names of the entries are the checkpoint's observation layout: a policy trained on one
//! layout is refused by a build with another.

use crate::control::disturbance_observer::DisturbanceObserver;
use crate::control::history::History;
use crate::control::kind::ControllerKind;
use crate::control::settings::ControllerSettings;

/// What the agent measures of the plant at step i.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Measurement {
    /// Measured speed v [m/s].
    pub speed_mps: f64,
    /// Reference speed v_ref at the vehicle's position [m/s].
    pub ref_speed_mps: f64,
    /// Mean longitudinal acceleration over the last control step [m/s²].
    pub accel_mps2: f64,
}

impl Measurement {
    /// e = v − v_ref [m/s].
    pub fn speed_error_mps(&self) -> f64 {
        self.speed_mps - self.ref_speed_mps
    }
}

/// Builds observations and keeps the histories they need. `Copy`-sized, no heap.
#[derive(Debug, Clone)]
pub struct Observer {
    kind: ControllerKind,
    speed_scale: f64,
    accel_scale: f64,
    errors: Option<History>,
    mpc_commands: Option<History>,
    actions: History,
    predicted_inputs: usize,
    /// The agent's last action a_rl (the augmented state of AC³MPC).
    last_action: f64,
    /// AC³MPC with `observe_disturbance`: the `[mpc_dob]` Kalman filter of the MPC's model error,
    /// run on the measured speed and the applied command; its d̂ is the last entry.
    disturbance: Option<DisturbanceObserver>,
    /// Whether v and v_ref lead the observation (false only for AC³MPC with
    /// `observe_speeds = false`).
    speeds: bool,
    /// Whether the measured acceleration is the last entry (AC³MPC with `observe_accel`).
    accel: bool,
    /// The measured accelerations of the last recorded states, before the current one (AC³MPC
    /// with `accel_history` > 0).
    accels: Option<History>,
    /// The command u (saturated) of the last recorded step, which the filter sees acting over
    /// the next period.
    applied_command: f64,
    /// u_i − u_{i−1} of the last recorded step (u_{−1} = 0: the vehicle starts at rest), for
    /// the command-rate term of r3.
    command_change: f64,
    /// The measured mean acceleration of the last recorded state (that of step i − 1) [m/s²],
    /// for the acceleration-change term of r3.
    recorded_accel_mps2: f64,
}

impl Observer {
    /// The observer of a learnt controller; `model_accel_gain_mps2` is the MPC's `accel_gain`
    /// (the model the disturbance estimate of AC³MPC's `observe_disturbance` refers to).
    /// Panics for [`ControllerKind::Mpc`] and [`ControllerKind::MpcDob`], which have no agent
    /// (callers branch on [`ControllerKind::uses_agent`]), and for a gain that is not finite
    /// and > 0 when the disturbance is observed.
    pub fn new(kind: ControllerKind, s: &ControllerSettings, model_accel_gain_mps2: f64) -> Self {
        let (errors, mpc_commands, actions, predicted) = match kind {
            ControllerKind::Mpc | ControllerKind::MpcDob => {
                panic!("the {kind} controller has no agent to observe for")
            }
            ControllerKind::Ac => (Some(s.ac.error_history), None, s.ac.action_history, 0),
            ControllerKind::Ac2Mpc => (
                Some(s.ac2mpc.error_history),
                Some(s.ac2mpc.mpc_history),
                s.ac2mpc.action_history,
                0,
            ),
            ControllerKind::Ac3Mpc => (
                None,
                Some(s.ac3mpc.mpc_history),
                s.ac3mpc.action_history,
                s.ac3mpc.predicted_inputs,
            ),
        };
        Self {
            kind,
            speed_scale: s.speed_scale_mps,
            accel_scale: s.accel_scale_mps2,
            errors: errors.map(History::new),
            mpc_commands: mpc_commands.map(History::new),
            actions: History::new(actions),
            predicted_inputs: predicted,
            last_action: 0.0,
            disturbance: (kind == ControllerKind::Ac3Mpc && s.ac3mpc.observe_disturbance).then(
                || {
                    DisturbanceObserver::new(&s.mpc_dob, model_accel_gain_mps2, s.control_period_s)
                        .unwrap_or_else(|e| panic!("AC³MPC's observed disturbance: {e}"))
                },
            ),
            speeds: kind != ControllerKind::Ac3Mpc || s.ac3mpc.observe_speeds,
            accel: kind == ControllerKind::Ac3Mpc && s.ac3mpc.observe_accel,
            accels: (kind == ControllerKind::Ac3Mpc
                && s.ac3mpc.observe_accel
                && s.ac3mpc.accel_history > 0)
                .then(|| History::new(s.ac3mpc.accel_history)),
            applied_command: 0.0,
            command_change: 0.0,
            recorded_accel_mps2: 0.0,
        }
    }

    /// The controller this observer is for.
    pub fn kind(&self) -> ControllerKind {
        self.kind
    }

    /// Length of the observation vector.
    pub fn dim(&self) -> usize {
        self.names().len()
    }

    /// Names of the observation entries, in order (the checkpoint's layout).
    pub fn names(&self) -> Vec<String> {
        let mut names = if self.speeds {
            vec!["speed".to_string(), "ref_speed".to_string()]
        } else {
            Vec::new()
        };
        let hist = |names: &mut Vec<String>, base: &str, h: &Option<History>| {
            if let Some(h) = h {
                names.extend((0..h.len()).map(|i| format!("{base}[-{}]", h.len() - i)));
            }
        };
        match self.kind {
            ControllerKind::Mpc | ControllerKind::MpcDob => {
                unreachable!("no observer for {}", self.kind)
            }
            ControllerKind::Ac => {
                names.extend(["speed_error".into(), "accel".into()]);
                hist(&mut names, "speed_error", &self.errors);
            }
            ControllerKind::Ac2Mpc => {
                hist(&mut names, "speed_error", &self.errors);
                hist(&mut names, "a_mpc", &self.mpc_commands);
            }
            ControllerKind::Ac3Mpc => {
                names.extend(["speed_error".into(), "a_rl".into()]);
                hist(&mut names, "a_mpc", &self.mpc_commands);
                names.extend((1..=self.predicted_inputs).map(|k| format!("a_mpc_pred[+{k}]")));
            }
        }
        hist(&mut names, "action", &Some(self.actions));
        if self.disturbance.is_some() {
            names.push("d_hat".into());
        }
        hist(&mut names, "accel", &self.accels);
        if self.accel {
            names.push("accel".into());
        }
        names
    }

    /// Back to the start of an episode: histories zero.
    pub fn reset(&mut self) {
        for h in [&mut self.errors, &mut self.mpc_commands, &mut self.accels]
            .into_iter()
            .flatten()
        {
            h.clear();
        }
        self.actions.clear();
        self.last_action = 0.0;
        if let Some(d) = &mut self.disturbance {
            d.reset();
        }
        self.applied_command = 0.0;
        self.command_change = 0.0;
        self.recorded_accel_mps2 = 0.0;
    }

    /// Writes the observation of step i into `obs` (length [`Observer::dim`]).
    /// `predicted_a_mpc` is the last plan's predicted command sequence û_mpc (its element 0 was
    /// applied at step i − 1, so elements 1..=k are the predictions for steps i..i+k−1); only
    /// AC³MPC reads it, and a shorter slice is padded with its last value (zeros if empty).
    pub fn observe(&self, m: &Measurement, predicted_a_mpc: &[f64], obs: &mut [f32]) {
        let vs = self.speed_scale;
        let mut n = 0;
        if self.speeds {
            obs[0] = (m.speed_mps / vs) as f32;
            obs[1] = (m.ref_speed_mps / vs) as f32;
            n = 2;
        }
        let extra = match self.kind {
            ControllerKind::Mpc | ControllerKind::MpcDob => {
                unreachable!("no observer for {}", self.kind)
            }
            ControllerKind::Ac => Some(m.accel_mps2 / self.accel_scale),
            ControllerKind::Ac2Mpc => None,
            ControllerKind::Ac3Mpc => Some(self.last_action),
        };
        if let Some(extra) = extra {
            obs[n] = (m.speed_error_mps() / vs) as f32;
            obs[n + 1] = extra as f32;
            n += 2;
        }
        if let Some(h) = &self.errors {
            h.write_scaled(&mut obs[n..], vs);
            n += h.len();
        }
        if let Some(h) = &self.mpc_commands {
            h.write_scaled(&mut obs[n..], 1.0);
            n += h.len();
        }
        for k in 1..=self.predicted_inputs {
            let v = predicted_a_mpc
                .get(k)
                .or(predicted_a_mpc.last())
                .copied()
                .unwrap_or(0.0);
            obs[n] = v as f32;
            n += 1;
        }
        self.actions.write_scaled(&mut obs[n..], 1.0);
        n += self.actions.len();
        if let Some(d) = &self.disturbance {
            obs[n] = d.disturbance() as f32;
            n += 1;
        }
        if let Some(h) = &self.accels {
            h.write_scaled(&mut obs[n..], self.accel_scale);
            n += h.len();
        }
        if self.accel {
            obs[n] = (m.accel_mps2 / self.accel_scale) as f32;
        }
    }

    /// Records step i once its command is known: the speed error, the MPC's command a_mpc and
    /// the agent's action (a_rl, or the whole command for AC).
    pub fn record(&mut self, m: &Measurement, a_mpc: f64, action: f64) {
        if let Some(h) = &mut self.errors {
            h.push(m.speed_error_mps());
        }
        if let Some(h) = &mut self.mpc_commands {
            h.push(a_mpc);
        }
        if let Some(h) = &mut self.accels {
            h.push(m.accel_mps2);
        }
        self.actions.push(action);
        self.last_action = action;
        if let Some(d) = &mut self.disturbance {
            // m is state i, reached under the command of step i − 1; the estimate the next
            // observation carries is therefore one period old (the filter settles over ~28).
            d.update(m.speed_mps, self.applied_command);
        }
        let u = (a_mpc + action).clamp(-1.0, 1.0);
        self.command_change = u - self.applied_command;
        self.applied_command = u;
        self.recorded_accel_mps2 = m.accel_mps2;
    }

    /// The measured mean acceleration of the last recorded state [m/s²] (0 after a reset).
    pub fn recorded_accel_mps2(&self) -> f64 {
        self.recorded_accel_mps2
    }

    /// u_i − u_{i−1} of the last recorded step (the saturated command; 0 after a reset).
    pub fn command_change(&self) -> f64 {
        self.command_change
    }

    /// The agent's recent actions (for the σ terms of r1 and r2).
    pub fn actions(&self) -> &History {
        &self.actions
    }

    /// The agent's last action (0 after a reset).
    pub fn last_action(&self) -> f64 {
        self.last_action
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The shipped MPC's `accel_gain`.
    const GAIN: f64 = 4.0325;

    fn settings() -> ControllerSettings {
        crate::control::settings::shipped()
    }

    #[test]
    fn layouts_have_the_documented_entries() {
        let mut s = settings();
        // The paper's AC³MPC layout; the shipped one is checked below.
        s.ac3mpc.observe_speeds = true;
        s.ac3mpc.observe_disturbance = false;
        s.ac3mpc.observe_accel = false;
        let ac3 = Observer::new(ControllerKind::Ac3Mpc, &s, GAIN);
        let names = ac3.names();
        assert_eq!(names[..4], ["speed", "ref_speed", "speed_error", "a_rl"]);
        assert_eq!(
            names.len(),
            4 + s.ac3mpc.mpc_history + s.ac3mpc.predicted_inputs + s.ac3mpc.action_history
        );
        assert!(names.contains(&"a_mpc_pred[+1]".to_string()));
        let ac2 = Observer::new(ControllerKind::Ac2Mpc, &s, GAIN);
        assert_eq!(
            ac2.dim(),
            2 + s.ac2mpc.error_history + s.ac2mpc.mpc_history + s.ac2mpc.action_history
        );
        let ac = Observer::new(ControllerKind::Ac, &s, GAIN);
        assert_eq!(ac.dim(), 4 + s.ac.error_history + s.ac.action_history);
    }

    #[test]
    fn ac3mpc_observation_carries_the_cooperative_information() {
        let mut s = settings();
        s.ac3mpc.observe_speeds = true;
        s.ac3mpc.observe_disturbance = false;
        s.ac3mpc.observe_accel = false;
        let mut o = Observer::new(ControllerKind::Ac3Mpc, &s, GAIN);
        let m = Measurement {
            speed_mps: 5.0,
            ref_speed_mps: 8.0,
            accel_mps2: 1.0,
        };
        o.record(&m, 0.7, 0.2);
        let mut obs = vec![0.0f32; o.dim()];
        let plan = [0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1];
        o.observe(&m, &plan, &mut obs);
        assert_eq!(obs[..4], [0.5, 0.8, -0.3, 0.2]);
        let k = s.ac3mpc.mpc_history;
        assert_eq!(obs[4 + k - 1], 0.7); // newest MPC command
        assert_eq!(obs[4 + k..4 + k + 5], [0.6, 0.5, 0.4, 0.3, 0.2]); // û_mpc,i..
        assert_eq!(*obs.last().unwrap(), 0.2); // newest action
        // A short plan is padded with its last value.
        o.observe(&m, &[0.7, 0.6], &mut obs);
        assert_eq!(obs[4 + k..4 + k + 5], [0.6; 5]);
        o.reset();
        o.observe(&m, &[], &mut obs);
        assert_eq!(obs[3], 0.0);
        assert!(obs[4..].iter().all(|&v| v == 0.0));
    }

    #[test]
    fn shipped_ac3mpc_layout_has_d_hat_and_accel_and_no_speeds() {
        let s = settings();
        let names = Observer::new(ControllerKind::Ac3Mpc, &s, GAIN).names();
        assert_eq!(names[..2], ["speed_error", "a_rl"]);
        assert_eq!(names[names.len() - 2..], ["d_hat", "accel"]);
        assert_eq!(
            names.len(),
            4 + s.ac3mpc.mpc_history + s.ac3mpc.predicted_inputs + s.ac3mpc.action_history
        );
        // AC and AC²MPC keep v and v_ref.
        let ac2 = Observer::new(ControllerKind::Ac2Mpc, &s, GAIN).names();
        assert_eq!(ac2[..2], ["speed", "ref_speed"]);
    }

    #[test]
    fn observed_acceleration_is_the_last_entry_scaled_like_acs() {
        let mut s = settings();
        s.ac3mpc.observe_accel = false;
        let without = Observer::new(ControllerKind::Ac3Mpc, &s, GAIN);
        assert!(!without.names().contains(&"accel".to_string()));
        s.ac3mpc.observe_accel = true;
        let mut o = Observer::new(ControllerKind::Ac3Mpc, &s, GAIN);
        let names = o.names();
        assert_eq!(names.len(), without.dim() + 1);
        assert_eq!(names[names.len() - 2..], ["d_hat", "accel"]);
        let m = Measurement {
            speed_mps: 5.0,
            ref_speed_mps: 8.0,
            accel_mps2: -1.5,
        };
        o.record(&m, 0.5, 0.1);
        let mut obs = vec![0.0f32; o.dim()];
        o.observe(&m, &[], &mut obs);
        assert_eq!(obs[o.dim() - 1], (-1.5 / s.accel_scale_mps2) as f32);
        // d_hat keeps its place before it.
        let mut short = vec![0.0f32; without.dim()];
        let mut w = without.clone();
        w.record(&m, 0.5, 0.1);
        w.observe(&m, &[], &mut short);
        assert_eq!(obs[..without.dim()], short[..]);
        // AC and AC²MPC are not affected by the AC³MPC setting.
        let ac = Observer::new(ControllerKind::Ac, &s, GAIN).names();
        assert_eq!(ac.iter().filter(|n| *n == "accel").count(), 1);
        assert!(
            !Observer::new(ControllerKind::Ac2Mpc, &s, GAIN)
                .names()
                .contains(&"accel".to_string())
        );
    }

    #[test]
    fn past_accelerations_lead_the_current_one_oldest_first() {
        let mut s = settings();
        s.ac3mpc.accel_history = 2;
        let mut o = Observer::new(ControllerKind::Ac3Mpc, &s, GAIN);
        let names = o.names();
        assert_eq!(
            names[names.len() - 4..],
            ["d_hat", "accel[-2]", "accel[-1]", "accel"]
        );
        let at = |accel_mps2| Measurement {
            speed_mps: 5.0,
            ref_speed_mps: 5.0,
            accel_mps2,
        };
        for a in [0.3, -0.6, 1.2] {
            o.record(&at(a), 0.0, 0.0);
        }
        let mut obs = vec![0.0f32; o.dim()];
        o.observe(&at(0.9), &[], &mut obs);
        let k = s.accel_scale_mps2;
        assert_eq!(
            obs[o.dim() - 3..],
            [(-0.6 / k) as f32, (1.2 / k) as f32, (0.9 / k) as f32]
        );
        o.reset();
        o.observe(&at(0.9), &[], &mut obs);
        assert_eq!(obs[o.dim() - 3..o.dim() - 1], [0.0, 0.0]);
        // Without the current acceleration there is nothing for them to lead: refused.
        s.ac3mpc.observe_accel = false;
        let check = crate::config::Check::new(std::path::Path::new("controllers.toml"));
        let err = crate::config::Validate::validate(&s, &check)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("ac3mpc.accel_history") && err.contains("observe_accel"),
            "{err}"
        );
    }

    #[test]
    fn observed_disturbance_follows_the_model_error_of_the_applied_command() {
        let mut s = settings();
        s.ac3mpc.observe_speeds = true;
        s.ac3mpc.observe_disturbance = false;
        s.ac3mpc.observe_accel = false;
        assert!(
            !Observer::new(ControllerKind::Ac3Mpc, &s, GAIN)
                .names()
                .contains(&"d_hat".to_string())
        );
        s.ac3mpc.observe_disturbance = true;
        let mut o = Observer::new(ControllerKind::Ac3Mpc, &s, GAIN);
        let names = o.names();
        assert_eq!(names.last().map(String::as_str), Some("d_hat"));
        // Without the speeds the error comes first.
        s.ac3mpc.observe_speeds = false;
        let mut short = Observer::new(ControllerKind::Ac3Mpc, &s, GAIN);
        let mut short_obs = vec![0.0f32; short.dim()];
        short.record(
            &Measurement {
                speed_mps: 5.0,
                ref_speed_mps: 8.0,
                accel_mps2: 0.0,
            },
            0.5,
            0.1,
        );
        short.observe(
            &Measurement {
                speed_mps: 5.0,
                ref_speed_mps: 8.0,
                accel_mps2: 0.0,
            },
            &[],
            &mut short_obs,
        );
        assert_eq!(short_obs[..2], [-0.3, 0.1]);
        assert_eq!(short.dim() + 2, o.dim());
        // The plant follows v' = GAIN·(u − d) with d = 0.25; u = a_mpc + a_rl = 0.5 + 0.1.
        let (d, u) = (0.25, 0.6);
        let mut obs = vec![0.0f32; o.dim()];
        let mut v = 2.0;
        for _ in 0..60 {
            let m = Measurement {
                speed_mps: v,
                ref_speed_mps: 8.0,
                accel_mps2: 0.0,
            };
            o.record(&m, 0.5, 0.1);
            v += s.control_period_s * GAIN * (u - d);
        }
        let m = Measurement {
            speed_mps: v,
            ref_speed_mps: 8.0,
            accel_mps2: 0.0,
        };
        o.observe(&m, &[], &mut obs);
        let d_hat = f64::from(*obs.last().unwrap());
        assert!((d_hat - d).abs() < 0.005, "d_hat {d_hat}");
        o.reset();
        o.observe(&m, &[], &mut obs);
        assert_eq!(*obs.last().unwrap(), s.mpc_dob.initial_disturbance as f32);
    }
}
