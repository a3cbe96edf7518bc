//! The typed `configs/vehicle.toml`: the reference vehicle (Polaris MRZR class) in SI units.
//!
//! Figures from `vehicle-polaris-mrzr.md` (Project Chrono's Polaris model): mass, wheelbase,
//! L_r, wheel radius/width/inertia, engine map, gear ratios, upshift speed, brake torque.
//! Figures that file does not give are documented assumptions in `docs/plant.md`: CoG height,
//! drag area, downshift speed, final drive ratio, driveline efficiency, governor
//! speed, actuator time constant, steering bounds and the numerical regularisation speeds.

use serde::Deserialize;

use crate::config::{Check, ConfigError, Validate};

/// Standard gravity [m/s²].
pub const GRAVITY_MPS2: f64 = 9.80665;

/// The whole vehicle.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleParams {
    pub chassis: ChassisParams,
    pub wheel: WheelParams,
    pub engine: EngineParams,
    pub transmission: TransmissionParams,
    pub brakes: BrakeParams,
    pub actuator: ActuatorParams,
    pub steering: SteeringParams,
    pub numerics: NumericsParams,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChassisParams {
    /// Total mass [kg].
    pub mass_kg: f64,
    /// Wheelbase L [m].
    pub wheelbase_m: f64,
    /// Distance from the centre of gravity to the rear axle L_r [m].
    pub cog_to_rear_axle_m: f64,
    /// Height of the centre of gravity above ground, for load transfer [m].
    pub cog_height_m: f64,
    /// Drag coefficient times frontal area C_d·A [m²].
    pub drag_area_m2: f64,
    /// Air density ρ [kg/m³].
    pub air_density_kgpm3: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WheelParams {
    pub radius_m: f64,
    pub width_m: f64,
    /// Spin inertia of one wheel with tyre [kg·m²].
    pub spin_inertia_kgm2: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EngineParams {
    /// Full-throttle torque map, `[engine speed rpm, torque N·m]` points, rpm increasing from 0.
    pub full_throttle_torque: Vec<[f64; 2]>,
    /// Zero-throttle (engine braking) torque map, same layout, torques ≤ 0.
    pub zero_throttle_torque: Vec<[f64; 2]>,
    /// Governor speed [rpm]: above the last full-throttle point the torque falls linearly to
    /// zero at this speed.
    pub governor_rpm: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TransmissionParams {
    /// Forward gear ratios as output/input speed ratios (Chrono convention), increasing.
    pub gear_ratios: Vec<f64>,
    /// Shift up when the engine exceeds this speed [rpm].
    pub upshift_rpm: f64,
    /// Shift down when the engine falls below this speed [rpm].
    pub downshift_rpm: f64,
    /// Final drive (differential) output/input speed ratio [-].
    pub final_drive_ratio: f64,
    /// Driveline efficiency applied to the engine torque [-].
    pub efficiency: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BrakeParams {
    /// Brake torque per wheel at full brake command [N·m].
    pub max_torque_per_wheel_nm: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ActuatorParams {
    /// Time constant τ of the first-order lag between commanded and applied u [s].
    pub time_constant_s: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SteeringParams {
    /// Largest road-wheel steering angle |δ| [rad].
    pub max_angle_rad: f64,
    /// Largest steering rate |δ̇| [rad/s].
    pub max_rate_radps: f64,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NumericsParams {
    /// Speed floor of the regularised slip `s = (ωr − v)/max(|ωr|, |v|, floor)` [m/s].
    pub slip_speed_floor_mps: f64,
    /// Speed over which motion resistance fades in from standstill, `R·tanh(v/v_fade)` [m/s].
    pub resistance_fade_speed_mps: f64,
    /// Time constant of the pitch response that carries the load transfer [s].
    pub pitch_time_constant_s: f64,
}

fn check_map(
    check: &Check<'_>,
    field: &str,
    map: &[[f64; 2]],
    sign: f64,
) -> Result<(), ConfigError> {
    if map.len() < 2 {
        return Err(check.invalid(field, "needs at least two [rpm, torque_nm] points"));
    }
    if map[0][0] != 0.0 {
        return Err(check.invalid(field, "the first point must be at 0 rpm"));
    }
    for (i, p) in map.iter().enumerate() {
        let name = format!("{field}[{i}]");
        check.range(&name, p[0], 0.0, 20_000.0)?;
        if i > 0 && p[0] <= map[i - 1][0] {
            return Err(check.invalid(&name, "engine speeds must be strictly increasing"));
        }
        let t = p[1] * sign;
        if !(t.is_finite() && (0.0..=5_000.0).contains(&t)) {
            let rule = if sign > 0.0 {
                "in [0, 5000] N·m"
            } else {
                "in [-5000, 0] N·m"
            };
            return Err(check.out_of_range(&name, p[1], rule.into()));
        }
    }
    Ok(())
}

impl Validate for VehicleParams {
    fn validate(&self, check: &Check<'_>) -> Result<(), ConfigError> {
        let c = check.nested("chassis");
        let ch = &self.chassis;
        c.range("mass_kg", ch.mass_kg, 50.0, 100_000.0)?;
        c.range("wheelbase_m", ch.wheelbase_m, 0.5, 20.0)?;
        c.range(
            "cog_to_rear_axle_m",
            ch.cog_to_rear_axle_m,
            0.0,
            ch.wheelbase_m,
        )?;
        c.range("cog_height_m", ch.cog_height_m, 0.0, 5.0)?;
        c.range("drag_area_m2", ch.drag_area_m2, 0.0, 50.0)?;
        c.range("air_density_kgpm3", ch.air_density_kgpm3, 0.0, 5.0)?;

        let w = check.nested("wheel");
        w.range("radius_m", self.wheel.radius_m, 0.05, 3.0)?;
        w.range("width_m", self.wheel.width_m, 0.02, 3.0)?;
        w.range(
            "spin_inertia_kgm2",
            self.wheel.spin_inertia_kgm2,
            0.01,
            1000.0,
        )?;

        let e = check.nested("engine");
        check_map(
            &e,
            "full_throttle_torque",
            &self.engine.full_throttle_torque,
            1.0,
        )?;
        check_map(
            &e,
            "zero_throttle_torque",
            &self.engine.zero_throttle_torque,
            -1.0,
        )?;
        let last = self
            .engine
            .full_throttle_torque
            .last()
            .map_or(0.0, |p| p[0]);
        e.range(
            "governor_rpm",
            self.engine.governor_rpm,
            last + 1.0,
            20_000.0,
        )?;

        let t = check.nested("transmission");
        let tr = &self.transmission;
        if tr.gear_ratios.is_empty() || tr.gear_ratios.len() > 16 {
            return Err(t.invalid("gear_ratios", "needs 1 to 16 forward gears"));
        }
        for (i, r) in tr.gear_ratios.iter().enumerate() {
            let name = format!("gear_ratios[{i}]");
            t.range(&name, *r, 1e-3, 100.0)?;
            if i > 0 && *r <= tr.gear_ratios[i - 1] {
                return Err(t.invalid(&name, "gear ratios (output/input speed) must increase"));
            }
        }
        t.range("upshift_rpm", tr.upshift_rpm, 100.0, 20_000.0)?;
        t.range("downshift_rpm", tr.downshift_rpm, 0.0, tr.upshift_rpm)?;
        // Hysteresis: right after an upshift the engine must sit above the downshift speed, or
        // the box would hunt between two gears.
        for i in 1..tr.gear_ratios.len() {
            let after = tr.upshift_rpm * tr.gear_ratios[i - 1] / tr.gear_ratios[i];
            if tr.downshift_rpm >= after {
                return Err(t.out_of_range(
                    "downshift_rpm",
                    tr.downshift_rpm,
                    format!(
                        "below {after:.1} rpm, the engine speed right after the upshift into gear {}",
                        i + 1
                    ),
                ));
            }
        }
        t.range("final_drive_ratio", tr.final_drive_ratio, 1e-3, 10.0)?;
        t.range("efficiency", tr.efficiency, 0.1, 1.0)?;

        check.nested("brakes").range(
            "max_torque_per_wheel_nm",
            self.brakes.max_torque_per_wheel_nm,
            0.0,
            100_000.0,
        )?;
        check.nested("actuator").range(
            "time_constant_s",
            self.actuator.time_constant_s,
            0.0,
            10.0,
        )?;
        let s = check.nested("steering");
        s.range("max_angle_rad", self.steering.max_angle_rad, 0.0, 1.5)?;
        s.range("max_rate_radps", self.steering.max_rate_radps, 0.0, 20.0)?;
        let n = check.nested("numerics");
        n.range(
            "slip_speed_floor_mps",
            self.numerics.slip_speed_floor_mps,
            1e-3,
            5.0,
        )?;
        n.range(
            "resistance_fade_speed_mps",
            self.numerics.resistance_fade_speed_mps,
            1e-3,
            5.0,
        )?;
        n.range(
            "pitch_time_constant_s",
            self.numerics.pitch_time_constant_s,
            0.0,
            5.0,
        )?;
        Ok(())
    }
}

impl VehicleParams {
    /// Distance from the centre of gravity to the front axle L_f [m].
    pub fn cog_to_front_axle_m(&self) -> f64 {
        self.chassis.wheelbase_m - self.chassis.cog_to_rear_axle_m
    }

    /// Static normal load on one front wheel and one rear wheel on level ground [N].
    pub fn static_wheel_loads_n(&self) -> (f64, f64) {
        let w = self.chassis.mass_kg * GRAVITY_MPS2;
        let l = self.chassis.wheelbase_m;
        (
            0.5 * w * self.chassis.cog_to_rear_axle_m / l,
            0.5 * w * self.cog_to_front_axle_m() / l,
        )
    }
}
