//! Explicit RK4 discretisation of f_a over one control period, with the exact Jacobians of the
//! discrete map obtained by forward-mode differentiation through the RK4 stages.
//!
//! The MPC's equality constraints are `x_{i+1} = F(x_i, u_i, λ)` with this `F`, so the
//! sensitivities here are the exact derivatives of the constraint the solver sees (not of the
//! continuous model), which is what makes the SQP fixed point a KKT point of the NLP.

// Index loops mirror the matrix and stage notation of the formulas (docs/mpc.md).
#![allow(clippy::needless_range_loop)]

use super::{Bicycle, Input, NU, NX, State};

/// Number of parameters the sensitivity is taken against: x (6), u (2), λ (1).
const NP: usize = NX + NU + 1;

/// `F(x, u, λ)` and its Jacobians for one control period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepSensitivity {
    /// The successor state `F(x, u, λ)`.
    pub next: State,
    /// `∂F/∂x` (row = output state, column = input state).
    pub a: [[f64; NX]; NX],
    /// `∂F/∂u`.
    pub b: [[f64; NU]; NX],
    /// `∂F/∂λ`.
    pub g: [f64; NX],
}

/// Explicit RK4 with `substeps` equal sub-intervals over a control period `ts_s`, holding `u`
/// and `λ` constant (zero-order hold, as the plant applies the command).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rk4 {
    model: Bicycle,
    ts_s: f64,
    substeps: usize,
}

impl Rk4 {
    /// A discretisation of `model` over `ts_s` seconds with `substeps >= 1` RK4 steps.
    pub fn new(model: Bicycle, ts_s: f64, substeps: usize) -> Self {
        assert!(substeps >= 1, "Rk4 needs at least one substep");
        Self {
            model,
            ts_s,
            substeps,
        }
    }

    /// The continuous model.
    pub fn model(&self) -> &Bicycle {
        &self.model
    }

    /// The control period (s).
    pub fn ts_s(&self) -> f64 {
        self.ts_s
    }

    /// The number of RK4 sub-intervals per control period.
    pub fn substeps(&self) -> usize {
        self.substeps
    }

    /// Which entries of `∂F/∂x`, `∂F/∂u`, `∂F/∂λ` can ever be nonzero: the identity plus the
    /// transitive closure of the continuous model's dependency graph (RK4 chains at least four
    /// evaluations of f, more than the longest dependency chain ω → δ → yaw → s_x).
    #[allow(clippy::type_complexity)]
    pub fn sensitivity_pattern() -> ([[bool; NX]; NX], [[bool; NU]; NX], [bool; NX]) {
        let (fx, fu, fl) = Bicycle::jacobian_pattern();
        // reach[i][j]: F_i depends on parameter j of p = [x, u, λ].
        let mut reach = [[false; NP]; NX];
        for (i, row) in reach.iter_mut().enumerate() {
            row[i] = true;
            row[..NX].iter_mut().zip(fx[i]).for_each(|(r, f)| *r |= f);
            row[NX..NX + NU]
                .iter_mut()
                .zip(fu[i])
                .for_each(|(r, f)| *r |= f);
            row[NX + NU] |= fl[i];
        }
        for _ in 0..NX {
            let prev = reach;
            for i in 0..NX {
                for l in 0..NX {
                    if fx[i][l] {
                        for j in 0..NP {
                            reach[i][j] |= prev[l][j];
                        }
                    }
                }
            }
        }
        let mut a = [[false; NX]; NX];
        let mut b = [[false; NU]; NX];
        let mut g = [false; NX];
        for i in 0..NX {
            a[i].copy_from_slice(&reach[i][..NX]);
            b[i].copy_from_slice(&reach[i][NX..NX + NU]);
            g[i] = reach[i][NX + NU];
        }
        (a, b, g)
    }

    /// `F(x, u, λ)`: the state one control period later.
    pub fn step(&self, x: &State, u: &Input, lambda: f64) -> State {
        let h = self.ts_s / self.substeps as f64;
        let mut x = *x;
        for _ in 0..self.substeps {
            let k1 = self.model.derivative(&x, u, lambda);
            let k2 = self.model.derivative(&axpy(&x, 0.5 * h, &k1), u, lambda);
            let k3 = self.model.derivative(&axpy(&x, 0.5 * h, &k2), u, lambda);
            let k4 = self.model.derivative(&axpy(&x, h, &k3), u, lambda);
            for i in 0..NX {
                x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
            }
        }
        x
    }

    /// `F(x, u, λ)` with its exact Jacobians (forward mode through every RK4 stage).
    pub fn step_with_sensitivity(&self, x: &State, u: &Input, lambda: f64) -> StepSensitivity {
        let h = self.ts_s / self.substeps as f64;
        let mut x = *x;
        // s[i][j] = ∂x_i/∂p_j with p = [x0, u, λ].
        let mut s = [[0.0; NP]; NX];
        for (i, row) in s.iter_mut().enumerate() {
            row[i] = 1.0;
        }
        for _ in 0..self.substeps {
            let (k1, d1) = self.stage(&x, &s, u, lambda);
            let (x2, s2) = advance(&x, &s, 0.5 * h, &k1, &d1);
            let (k2, d2) = self.stage(&x2, &s2, u, lambda);
            let (x3, s3) = advance(&x, &s, 0.5 * h, &k2, &d2);
            let (k3, d3) = self.stage(&x3, &s3, u, lambda);
            let (x4, s4) = advance(&x, &s, h, &k3, &d3);
            let (k4, d4) = self.stage(&x4, &s4, u, lambda);
            for i in 0..NX {
                x[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
                for j in 0..NP {
                    s[i][j] += h / 6.0 * (d1[i][j] + 2.0 * d2[i][j] + 2.0 * d3[i][j] + d4[i][j]);
                }
            }
        }
        let mut out = StepSensitivity {
            next: x,
            a: [[0.0; NX]; NX],
            b: [[0.0; NU]; NX],
            g: [0.0; NX],
        };
        for i in 0..NX {
            out.a[i].copy_from_slice(&s[i][..NX]);
            out.b[i].copy_from_slice(&s[i][NX..NX + NU]);
            out.g[i] = s[i][NX + NU];
        }
        out
    }

    /// One RK4 stage: `k = f(x)` and `dk = ∂f/∂x·S + ∂f/∂p` (the direct dependence on u, λ).
    fn stage(
        &self,
        x: &State,
        s: &[[f64; NP]; NX],
        u: &Input,
        lambda: f64,
    ) -> (State, [[f64; NP]; NX]) {
        let (k, fx, fu, fl) = self.model.derivative_with_jacobians(x, u, lambda);
        let mut dk = [[0.0; NP]; NX];
        for i in 0..NX {
            for j in 0..NP {
                let mut acc = 0.0;
                for l in 0..NX {
                    acc += fx[i][l] * s[l][j];
                }
                dk[i][j] = acc;
            }
            for j in 0..NU {
                dk[i][NX + j] += fu[i][j];
            }
            dk[i][NX + NU] += fl[i];
        }
        (k, dk)
    }
}

fn axpy(x: &State, h: f64, k: &State) -> State {
    let mut out = *x;
    for i in 0..NX {
        out[i] += h * k[i];
    }
    out
}

fn advance(
    x: &State,
    s: &[[f64; NP]; NX],
    h: f64,
    k: &State,
    dk: &[[f64; NP]; NX],
) -> (State, [[f64; NP]; NX]) {
    let mut s_out = *s;
    for i in 0..NX {
        for j in 0..NP {
            s_out[i][j] += h * dk[i][j];
        }
    }
    (axpy(x, h, k), s_out)
}

#[cfg(test)]
mod tests {
    use super::super::{BicycleParams, V};
    use super::*;

    fn rk4(substeps: usize) -> Rk4 {
        Rk4::new(
            Bicycle::new(BicycleParams {
                wheelbase_m: 2.715,
                rear_axle_to_cg_m: 1.075,
                accel_gain: 3.0,
            }),
            0.1,
            substeps,
        )
    }

    #[test]
    fn speed_update_is_exact_for_linear_a_rl() {
        // v̇ = g(a − a_rl − λt) is a polynomial in t, which RK4 integrates exactly.
        let d = rk4(1);
        let x = [0.0, 0.0, 0.0, 0.0, 5.0, 0.2];
        let next = d.step(&x, &[0.7, 0.0], 0.3);
        let expected = 5.0 + 3.0 * ((0.7 - 0.2) * 0.1 - 0.3 * 0.1 * 0.1 / 2.0);
        assert!((next[V] - expected).abs() < 1e-14);
        assert!((next[5] - (0.2 + 0.03)).abs() < 1e-15);
    }

    #[test]
    fn sensitivities_match_finite_differences_of_the_discrete_map() {
        for substeps in [1, 3] {
            let d = rk4(substeps);
            let x = [1.0, 0.5, 0.4, -0.25, 6.0, 0.15];
            let u = [0.3, 0.2];
            let lambda = -0.1;
            let sens = d.step_with_sensitivity(&x, &u, lambda);
            let plain = d.step(&x, &u, lambda);
            for i in 0..NX {
                assert!((plain[i] - sens.next[i]).abs() < 1e-14);
            }
            let h = 1e-6;
            for j in 0..NX {
                let (mut xp, mut xm) = (x, x);
                xp[j] += h;
                xm[j] -= h;
                let (p, m) = (d.step(&xp, &u, lambda), d.step(&xm, &u, lambda));
                for i in 0..NX {
                    let fd = (p[i] - m[i]) / (2.0 * h);
                    assert!((fd - sens.a[i][j]).abs() < 1e-7, "A[{i}][{j}]");
                }
            }
            for j in 0..NU {
                let (mut up, mut um) = (u, u);
                up[j] += h;
                um[j] -= h;
                let (p, m) = (d.step(&x, &up, lambda), d.step(&x, &um, lambda));
                for i in 0..NX {
                    let fd = (p[i] - m[i]) / (2.0 * h);
                    assert!((fd - sens.b[i][j]).abs() < 1e-7, "B[{i}][{j}]");
                }
            }
            let (p, m) = (d.step(&x, &u, lambda + h), d.step(&x, &u, lambda - h));
            for i in 0..NX {
                assert!(
                    ((p[i] - m[i]) / (2.0 * h) - sens.g[i]).abs() < 1e-7,
                    "G[{i}]"
                );
            }
            let (pa, pb, pg) = Rk4::sensitivity_pattern();
            for i in 0..NX {
                for j in 0..NX {
                    assert!(
                        pa[i][j] || sens.a[i][j] == 0.0,
                        "A[{i}][{j}] outside pattern"
                    );
                    // Every pattern entry is really used at a generic point.
                    assert!(
                        !pa[i][j] || sens.a[i][j] != 0.0,
                        "A[{i}][{j}] never nonzero"
                    );
                }
                for j in 0..NU {
                    assert!(
                        pb[i][j] || sens.b[i][j] == 0.0,
                        "B[{i}][{j}] outside pattern"
                    );
                    assert!(
                        !pb[i][j] || sens.b[i][j] != 0.0,
                        "B[{i}][{j}] never nonzero"
                    );
                }
                assert!(pg[i] || sens.g[i] == 0.0, "G[{i}] outside pattern");
                assert!(!pg[i] || sens.g[i] != 0.0, "G[{i}] never nonzero");
            }
        }
    }
}
