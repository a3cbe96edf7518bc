//! Which controller runs: the paper's four and the offset-free MPC baseline.

use std::fmt;
use std::str::FromStr;

/// The paper's four controllers and the offset-free MPC baseline. All five are the same loop
/// with parts switched on or off.
///
/// The discriminants are the wire values (`EpisodeControl::controller`,
/// `RunSummary::controller`): one enum for the controller and the messages, as in
/// docs/messages.md. A new controller is a new value and a layout version bump.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u32)]
pub enum ControllerKind {
    /// Vanilla MPC on the kinematic bicycle (a_rl = 0, λ = 0).
    Mpc = 0,
    /// PPO alone: the agent's action is the whole throttle/brake command (reward r1, eq. 1).
    Ac = 1,
    /// Vanilla MPC + PPO compensation the MPC does not know about (reward r2, eq. 2).
    Ac2Mpc = 2,
    /// Augmented MPC that models a_rl and λ + cooperative PPO (reward r3, eq. 5).
    Ac3Mpc = 3,
    /// Offset-free MPC, the classical rival of AC³MPC: the augmented OCP with its a_rl state
    /// driven by a disturbance observer's estimate d̂ of the longitudinal model error (λ = 0),
    /// no agent; the plant gets a_mpc only.
    MpcDob = 4,
}

impl ControllerKind {
    /// All five, in the paper's table order, the baseline MPC+DOB last.
    pub const ALL: [ControllerKind; 5] = [
        Self::Mpc,
        Self::Ac,
        Self::Ac2Mpc,
        Self::Ac3Mpc,
        Self::MpcDob,
    ];
    /// The three that learn.
    pub const LEARNT: [ControllerKind; 3] = [Self::Ac, Self::Ac2Mpc, Self::Ac3Mpc];

    /// The wire value.
    pub const fn to_wire(self) -> u32 {
        self as u32
    }

    /// Lowercase name used on the command line, in files and in JSON.
    pub const fn name(self) -> &'static str {
        match self {
            Self::Mpc => "mpc",
            Self::Ac => "ac",
            Self::Ac2Mpc => "ac2mpc",
            Self::Ac3Mpc => "ac3mpc",
            Self::MpcDob => "mpc_dob",
        }
    }

    /// The paper's label (`AC³MPC`, ...), for tables and figures.
    pub const fn label(self) -> &'static str {
        match self {
            Self::Mpc => "MPC",
            Self::Ac => "AC",
            Self::Ac2Mpc => "AC²MPC",
            Self::Ac3Mpc => "AC³MPC",
            Self::MpcDob => "MPC+DOB",
        }
    }

    /// Whether an MPC computes (part of) the command.
    pub const fn uses_mpc(self) -> bool {
        !matches!(self, Self::Ac)
    }

    /// Whether a PPO agent computes (part of) the command.
    pub const fn uses_agent(self) -> bool {
        !matches!(self, Self::Mpc | Self::MpcDob)
    }

    /// Whether the MPC models the agent's compensation: the agent's a_rl and λ feed the
    /// augmented OCP (AC³MPC only).
    pub const fn cooperative(self) -> bool {
        matches!(self, Self::Ac3Mpc)
    }

    /// Whether the MPC solves the augmented OCP (a_rl state, ȧ_rl = λ): AC³MPC, whose a_rl is
    /// the agent's, and MPC+DOB, whose a_rl is the disturbance observer's d̂.
    pub const fn augmented_ocp(self) -> bool {
        matches!(self, Self::Ac3Mpc | Self::MpcDob)
    }

    /// Whether a disturbance observer drives the augmented OCP's a_rl (MPC+DOB).
    pub const fn uses_disturbance_observer(self) -> bool {
        matches!(self, Self::MpcDob)
    }
}

impl TryFrom<u32> for ControllerKind {
    type Error = u32;

    /// The controller of a wire value; the value itself when it names none.
    fn try_from(value: u32) -> Result<Self, u32> {
        Self::ALL
            .into_iter()
            .find(|k| k.to_wire() == value)
            .ok_or(value)
    }
}

impl fmt::Display for ControllerKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An unknown controller name; lists the known ones.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown controller `{0}`; known: mpc, ac, ac2mpc, ac3mpc, mpc_dob")]
pub struct UnknownController(pub String);

impl FromStr for ControllerKind {
    type Err = UnknownController;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL
            .into_iter()
            .find(|k| k.name() == s)
            .ok_or_else(|| UnknownController(s.to_string()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_unknown_is_listed() {
        for k in ControllerKind::ALL {
            assert_eq!(k.name().parse::<ControllerKind>().unwrap(), k);
        }
        let e = "ac4".parse::<ControllerKind>().unwrap_err().to_string();
        assert_eq!(
            e,
            "unknown controller `ac4`; known: mpc, ac, ac2mpc, ac3mpc, mpc_dob"
        );
    }

    #[test]
    fn wire_values_round_trip() {
        for k in ControllerKind::ALL {
            assert_eq!(ControllerKind::try_from(k.to_wire()), Ok(k));
        }
        assert_eq!(ControllerKind::Ac3Mpc.to_wire(), 3);
        assert_eq!(ControllerKind::MpcDob.to_wire(), 4);
        assert_eq!(ControllerKind::try_from(5), Err(5));
    }

    #[test]
    fn parts_switch_as_in_the_paper() {
        use ControllerKind::*;
        assert!(Mpc.uses_mpc() && !Mpc.uses_agent());
        assert!(!Ac.uses_mpc() && Ac.uses_agent());
        assert!(Ac2Mpc.uses_mpc() && Ac2Mpc.uses_agent() && !Ac2Mpc.cooperative());
        assert!(Ac3Mpc.cooperative() && Ac3Mpc.augmented_ocp());
        assert!(MpcDob.uses_mpc() && !MpcDob.uses_agent());
        assert!(MpcDob.augmented_ocp() && !MpcDob.cooperative());
        assert!(MpcDob.uses_disturbance_observer());
        for k in [Mpc, Ac, Ac2Mpc, Ac3Mpc] {
            assert!(!k.uses_disturbance_observer(), "{k}");
        }
        assert!(!Mpc.augmented_ocp() && !Ac2Mpc.augmented_ocp());
        assert!(!ControllerKind::LEARNT.contains(&MpcDob));
    }
}
