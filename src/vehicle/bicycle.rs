//! Continuous-time augmented kinematic bicycle f_a (paper eq. 3) and its analytic Jacobians.

use super::{A_MPC, A_RL, DELTA, Input, NU, NX, OMEGA, SX, SY, State, V, YAW};

/// Geometry and longitudinal gain of the nominal model.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BicycleParams {
    /// Wheelbase L (m).
    pub wheelbase_m: f64,
    /// Distance from the rear axle to the centre of gravity L_r (m).
    pub rear_axle_to_cg_m: f64,
    /// Longitudinal gain a_gain (m/s² per unit command): `v̇ = a_gain·(a_mpc − a_rl)`.
    pub accel_gain: f64,
}

/// The augmented kinematic bicycle `ẋ = f_a(x, u, λ)`.
///
/// ```text
/// β     = atan(L_r/L · tan δ)
/// ṡ_x   = v·cos(yaw + β)
/// ṡ_y   = v·sin(yaw + β)
/// yaw'  = v/L · tan β
/// δ̇     = ω
/// v̇     = a_gain·(a_mpc − a_rl)
/// ȧ_rl  = λ
/// ```
///
/// The yaw rate is written `v/L·tan β` exactly as in the paper's eq. 3 (equal to
/// `v·L_r·tan δ / L²`), so the controller reproduces the published formulation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Bicycle {
    params: BicycleParams,
}

impl Bicycle {
    /// A model with the given parameters (checked by the caller's config validation).
    pub fn new(params: BicycleParams) -> Self {
        Self { params }
    }

    /// The parameters.
    pub fn params(&self) -> &BicycleParams {
        &self.params
    }

    /// The vehicle body slip angle β (rad) for a steering angle δ (rad).
    pub fn slip_angle(&self, delta: f64) -> f64 {
        (self.ratio() * delta.tan()).atan()
    }

    fn ratio(&self) -> f64 {
        self.params.rear_axle_to_cg_m / self.params.wheelbase_m
    }

    /// `f_a(x, u, λ)`.
    pub fn derivative(&self, x: &State, u: &Input, lambda: f64) -> State {
        let l = self.params.wheelbase_m;
        let k = self.ratio();
        let tan_d = x[DELTA].tan();
        let beta = (k * tan_d).atan();
        let heading = x[YAW] + beta;
        let v = x[V];
        let mut dx = [0.0; NX];
        dx[SX] = v * heading.cos();
        dx[SY] = v * heading.sin();
        dx[YAW] = v / l * (k * tan_d);
        dx[DELTA] = u[OMEGA];
        dx[V] = self.params.accel_gain * (u[A_MPC] - x[A_RL]);
        dx[A_RL] = lambda;
        dx
    }

    /// `f_a` and its Jacobians `∂f/∂x` (6×6), `∂f/∂u` (6×2) and `∂f/∂λ` (6).
    #[allow(clippy::type_complexity)]
    pub fn derivative_with_jacobians(
        &self,
        x: &State,
        u: &Input,
        lambda: f64,
    ) -> (State, [[f64; NX]; NX], [[f64; NU]; NX], [f64; NX]) {
        let l = self.params.wheelbase_m;
        let k = self.ratio();
        let g = self.params.accel_gain;
        let tan_d = x[DELTA].tan();
        let sec2 = 1.0 + tan_d * tan_d;
        let kt = k * tan_d;
        let beta = kt.atan();
        let dbeta = k * sec2 / (1.0 + kt * kt);
        let heading = x[YAW] + beta;
        let (sh, ch) = heading.sin_cos();
        let v = x[V];

        let f = self.derivative(x, u, lambda);
        let mut fx = [[0.0; NX]; NX];
        let mut fu = [[0.0; NU]; NX];
        let mut fl = [0.0; NX];

        fx[SX][YAW] = -v * sh;
        fx[SX][DELTA] = -v * sh * dbeta;
        fx[SX][V] = ch;
        fx[SY][YAW] = v * ch;
        fx[SY][DELTA] = v * ch * dbeta;
        fx[SY][V] = sh;
        fx[YAW][DELTA] = v / l * k * sec2;
        fx[YAW][V] = kt / l;
        fu[DELTA][OMEGA] = 1.0;
        fu[V][A_MPC] = g;
        fx[V][A_RL] = -g;
        fl[A_RL] = 1.0;
        (f, fx, fu, fl)
    }

    /// Which entries of `∂f/∂x`, `∂f/∂u`, `∂f/∂λ` can ever be nonzero (the structure of the
    /// formulas above; a unit test checks the Jacobians are exactly zero elsewhere).
    #[allow(clippy::type_complexity)]
    pub fn jacobian_pattern() -> ([[bool; NX]; NX], [[bool; NU]; NX], [bool; NX]) {
        let mut fx = [[false; NX]; NX];
        let mut fu = [[false; NU]; NX];
        let mut fl = [false; NX];
        for row in [SX, SY] {
            fx[row][YAW] = true;
            fx[row][DELTA] = true;
            fx[row][V] = true;
        }
        fx[YAW][DELTA] = true;
        fx[YAW][V] = true;
        fu[DELTA][OMEGA] = true;
        fu[V][A_MPC] = true;
        fx[V][A_RL] = true;
        fl[A_RL] = true;
        (fx, fu, fl)
    }

    /// Lateral acceleration `a_l = v²·tan(δ)/L` (m/s²), the algebraic output of the OCP.
    pub fn lateral_accel(&self, x: &State) -> f64 {
        x[V] * x[V] * x[DELTA].tan() / self.params.wheelbase_m
    }

    /// `a_l` and its partial derivatives with respect to `v` and `δ`.
    pub fn lateral_accel_with_gradient(&self, x: &State) -> (f64, f64, f64) {
        let l = self.params.wheelbase_m;
        let v = x[V];
        let t = x[DELTA].tan();
        (v * v * t / l, 2.0 * v * t / l, v * v * (1.0 + t * t) / l)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> Bicycle {
        Bicycle::new(BicycleParams {
            wheelbase_m: 2.715,
            rear_axle_to_cg_m: 1.075,
            accel_gain: 3.0,
        })
    }

    #[test]
    fn straight_driving_has_no_lateral_motion() {
        let m = model();
        let f = m.derivative(&[0.0, 0.0, 0.0, 0.0, 5.0, 0.0], &[0.0, 0.0], 0.0);
        assert_eq!(f, [5.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn speed_derivative_is_gain_times_net_command() {
        let m = model();
        let f = m.derivative(&[0.0, 0.0, 0.0, 0.0, 5.0, 0.2], &[0.5, 0.0], 0.1);
        assert!((f[V] - 3.0 * 0.3).abs() < 1e-15);
        assert_eq!(f[A_RL], 0.1);
    }

    #[test]
    fn jacobians_match_central_differences() {
        let m = model();
        let x = [1.0, -2.0, 0.3, 0.2, 4.0, 0.1];
        let u = [0.4, -0.1];
        let lambda = 0.05;
        let (_, fx, fu, fl) = m.derivative_with_jacobians(&x, &u, lambda);
        let h = 1e-6;
        for j in 0..NX {
            let (mut xp, mut xm) = (x, x);
            xp[j] += h;
            xm[j] -= h;
            let (p, q) = (m.derivative(&xp, &u, lambda), m.derivative(&xm, &u, lambda));
            for i in 0..NX {
                let fd = (p[i] - q[i]) / (2.0 * h);
                assert!(
                    (fd - fx[i][j]).abs() < 1e-7,
                    "fx[{i}][{j}] {fd} vs {}",
                    fx[i][j]
                );
            }
        }
        for j in 0..NU {
            let (mut up, mut um) = (u, u);
            up[j] += h;
            um[j] -= h;
            let (p, q) = (m.derivative(&x, &up, lambda), m.derivative(&x, &um, lambda));
            for i in 0..NX {
                let fd = (p[i] - q[i]) / (2.0 * h);
                assert!((fd - fu[i][j]).abs() < 1e-7, "fu[{i}][{j}]");
            }
        }
        let (p, q) = (
            m.derivative(&x, &u, lambda + h),
            m.derivative(&x, &u, lambda - h),
        );
        for i in 0..NX {
            assert!(((p[i] - q[i]) / (2.0 * h) - fl[i]).abs() < 1e-7, "fl[{i}]");
        }
        let (px, pu, pl) = Bicycle::jacobian_pattern();
        for i in 0..NX {
            for j in 0..NX {
                assert!(
                    px[i][j] || fx[i][j] == 0.0,
                    "fx[{i}][{j}] outside the pattern"
                );
            }
            for j in 0..NU {
                assert!(
                    pu[i][j] || fu[i][j] == 0.0,
                    "fu[{i}][{j}] outside the pattern"
                );
            }
            assert!(pl[i] || fl[i] == 0.0, "fl[{i}] outside the pattern");
        }
        let (_, dv, dd) = m.lateral_accel_with_gradient(&x);
        let mut xp = x;
        xp[V] += h;
        let mut xm = x;
        xm[V] -= h;
        assert!(((m.lateral_accel(&xp) - m.lateral_accel(&xm)) / (2.0 * h) - dv).abs() < 1e-7);
        let mut xp = x;
        xp[DELTA] += h;
        let mut xm = x;
        xm[DELTA] -= h;
        assert!(((m.lateral_accel(&xp) - m.lateral_accel(&xm)) / (2.0 * h) - dd).abs() < 1e-7);
    }
}
