//! The simulated plant: a Polaris MRZR-class vehicle on rigid or deformable terrain.
//!
//! Planar motion follows the kinematic bicycle geometry (the controller's state layout
//! `[x, y, yaw, δ, v]`); the longitudinal motion is a full dynamic model: engine map,
//! automatic transmission, locked 4WD driveline, brakes, first-order
//! actuator lag, wheel spin per axle, static and pitch-induced load transfer, grade from
//! rocks, aerodynamic drag, and the wheel–ground forces of [`terrain`]. See `docs/plant.md`.
//!
//! ```no_run
//! use ac3mpc::plant::{self, Plant, PlantCommand, terrain::TerrainCatalog};
//! # fn main() -> Result<(), Box<dyn std::error::Error>> {
//! let vehicle = plant::config::load_vehicle("configs/vehicle.toml".as_ref())?;
//! let settings = plant::config::load_plant("configs/plant.toml".as_ref())?.settings();
//! let terrain = TerrainCatalog::load("configs/terrains.toml".as_ref())?.get("T1").unwrap();
//! let mut p = Plant::new(&vehicle, terrain, settings)?;
//! let cmd = PlantCommand { throttle_brake: 0.5, steering_rate_radps: 0.0 };
//! for _ in 0..200 {
//!     let state = p.step(&cmd, 0.1);
//!     println!("{:.1} s  {:.2} m/s", state.time_s, state.speed_mps);
//! }
//! # Ok(()) }
//! ```

pub mod actuator;
pub mod brakes;
pub mod calibration;
pub mod config;
pub mod dynamics;
pub mod open_loop;
pub mod powertrain;
pub mod sensor;
pub mod terrain;
pub mod vehicle_params;

pub use vehicle_params::{GRAVITY_MPS2, VehicleParams};

use glam::DVec2;

use crate::config::{Check, Validate};
use actuator::FirstOrderLag;
use dynamics::{axle_loads_n, faded_resistance, regularised_slip, wheel_step};
use powertrain::{EngineMap, Transmission};
use sensor::SpeedSensor;
use terrain::{TerrainProfile, WheelGround};

/// Most physics sub-steps one [`Plant::step`] call runs (bounds the loop: 1000 s at 1 ms).
pub const MAX_SUBSTEPS: usize = 1_000_000;

/// Simulation settings that are not properties of the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlantSettings {
    /// Fixed physics step [s]. Default 1 ms.
    pub physics_dt_s: f64,
    /// Standard deviation of the speed sensor's noise [m/s]. Default 0 (off).
    pub sensor_noise_std_mps: f64,
    /// Seed of the sensor noise. Default 0.
    pub seed: u64,
}

impl Default for PlantSettings {
    fn default() -> Self {
        Self {
            physics_dt_s: 1e-3,
            sensor_noise_std_mps: 0.0,
            seed: 0,
        }
    }
}

/// Why a plant could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PlantError {
    #[error("physics_dt_s = {0} must be in [1e-5, 0.01] s")]
    PhysicsStep(f64),
    #[error("sensor_noise_std_mps = {0} must be finite and >= 0")]
    SensorNoise(f64),
    /// The vehicle parameters break a rule of `vehicle.toml` (built in code, not loaded).
    #[error("vehicle parameters: {0}")]
    Vehicle(String),
}

/// One control command, held for a control period.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PlantCommand {
    /// u ∈ [−1, 1]: u ≥ 0 throttle, u < 0 brake (values outside are clamped).
    pub throttle_brake: f64,
    /// Commanded steering rate δ̇ [rad/s] (clamped to the vehicle's bound).
    pub steering_rate_radps: f64,
}

/// The simulated vehicle's state after a control step (what the plant service publishes as the
/// `ipc::PlantState` message). Plain data, SI units.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct VehicleState {
    /// Simulated time [s].
    pub time_s: f64,
    /// Position of the centre of gravity [m].
    pub x_m: f64,
    pub y_m: f64,
    /// Heading [rad].
    pub yaw_rad: f64,
    /// Road-wheel steering angle δ [rad].
    pub steer_rad: f64,
    /// True longitudinal speed [m/s].
    pub speed_mps: f64,
    /// Speed as read by the sensor (with noise, if configured) [m/s].
    pub measured_speed_mps: f64,
    /// Mean longitudinal acceleration over the last control step [m/s²].
    pub accel_mps2: f64,
    /// Signed path distance travelled (the terrain coordinate) [m].
    pub distance_m: f64,
    /// Mean slip of the wheels over the last control step [-].
    pub mean_slip: f64,
    /// Mean static sinkage of the four wheels over the last control step [m].
    pub mean_sinkage_m: f64,
    /// Throttle/brake command after the actuator lag, at the end of the step [-].
    pub applied_u: f64,
    /// Engine speed [rpm].
    pub engine_rpm: f64,
    /// Engaged gear, 1-based.
    pub gear: f64,
    /// Body slip angle β of the kinematic bicycle [rad].
    pub slip_angle_rad: f64,
    /// Chassis pitch over the bumps (positive nose up) [rad].
    pub pitch_rad: f64,
    /// Wheel spin speed, the same for all four wheels (locked 4WD driveline) [rad/s].
    pub wheel_radps: f64,
}

/// Constants derived from the vehicle at construction.
#[derive(Debug, Clone)]
struct Geometry {
    mass_kg: f64,
    weight_n: f64,
    wheelbase_m: f64,
    cog_to_rear_m: f64,
    cog_to_front_m: f64,
    cog_height_m: f64,
    /// ½·ρ·C_dA [kg/m].
    drag_coef: f64,
    radius_m: f64,
    inertia_kgm2: f64,
    brake_max_nm: f64,
    max_steer_rad: f64,
    max_steer_rate_radps: f64,
    slip_floor_mps: f64,
    fade_mps: f64,
    /// Exact first-order factor of the pitch filter per physics step.
    pitch_alpha: f64,
}

/// The vehicle on its terrain. Allocates only in [`Plant::new`].
#[derive(Debug, Clone)]
pub struct Plant {
    geo: Geometry,
    engine: EngineMap,
    gearbox: Transmission,
    actuator: FirstOrderLag,
    sensor: SpeedSensor,
    profile: TerrainProfile,
    /// One wheel model per terrain patch.
    grounds: Vec<WheelGround>,
    dt_s: f64,
    // continuous state
    speed_mps: f64,
    /// Wheel spin speed of all four wheels (locked driveline) [rad/s].
    omega: f64,
    /// Filtered longitudinal force m·a that drives the load transfer [N].
    transfer_force_n: f64,
    /// Physics steps since the last reset (time = steps·dt, without summation drift).
    steps: u64,
    /// Sine of the chassis pitch in the last physics step.
    sin_pitch: f64,
    kin: KinematicsCache,
    state: VehicleState,
}

/// Trigonometry of the last steering angle and heading, recomputed only when they change.
#[derive(Debug, Clone, Copy)]
struct KinematicsCache {
    steer_rad: f64,
    tan_steer: f64,
    beta: f64,
    sin_beta: f64,
    heading_rad: f64,
    /// Unit vector of the velocity's direction, heading = yaw + β (world frame, x east,
    /// y north): the planar position integrates `v · heading_dir`.
    heading_dir: DVec2,
}

impl KinematicsCache {
    /// A cache that matches no angle, so the first step computes everything.
    const EMPTY: Self = Self {
        steer_rad: f64::NAN,
        tan_steer: 0.0,
        beta: 0.0,
        sin_beta: 0.0,
        heading_rad: f64::NAN,
        heading_dir: DVec2::X,
    };
}

impl Plant {
    /// A plant at rest at the origin in first gear. `vehicle` is validated again (cheap), so
    /// parameters built in code get the same checks as a loaded `vehicle.toml`.
    pub fn new(
        vehicle: &VehicleParams,
        profile: TerrainProfile,
        settings: PlantSettings,
    ) -> Result<Self, PlantError> {
        let dt = settings.physics_dt_s;
        if !(1e-5..=0.01).contains(&dt) {
            return Err(PlantError::PhysicsStep(dt));
        }
        let noise = settings.sensor_noise_std_mps;
        if !(noise.is_finite() && noise >= 0.0) {
            return Err(PlantError::SensorNoise(noise));
        }
        vehicle
            .validate(&Check::new(std::path::Path::new("(vehicle parameters)")))
            .map_err(|e| PlantError::Vehicle(e.to_string()))?;
        let ch = &vehicle.chassis;
        let pitch_tau = vehicle.numerics.pitch_time_constant_s;
        let geo = Geometry {
            mass_kg: ch.mass_kg,
            weight_n: ch.mass_kg * GRAVITY_MPS2,
            wheelbase_m: ch.wheelbase_m,
            cog_to_rear_m: ch.cog_to_rear_axle_m,
            cog_to_front_m: vehicle.cog_to_front_axle_m(),
            cog_height_m: ch.cog_height_m,
            drag_coef: 0.5 * ch.air_density_kgpm3 * ch.drag_area_m2,
            radius_m: vehicle.wheel.radius_m,
            inertia_kgm2: vehicle.wheel.spin_inertia_kgm2,
            brake_max_nm: vehicle.brakes.max_torque_per_wheel_nm,
            max_steer_rad: vehicle.steering.max_angle_rad,
            max_steer_rate_radps: vehicle.steering.max_rate_radps,
            slip_floor_mps: vehicle.numerics.slip_speed_floor_mps,
            fade_mps: vehicle.numerics.resistance_fade_speed_mps,
            pitch_alpha: if pitch_tau > 0.0 {
                1.0 - (-dt / pitch_tau).exp()
            } else {
                1.0
            },
        };
        let grounds = profile
            .patches()
            .iter()
            .map(|p| WheelGround::new(&p.terrain, vehicle.wheel.radius_m, vehicle.wheel.width_m))
            .collect();
        let mut plant = Self {
            geo,
            engine: EngineMap::new(&vehicle.engine),
            gearbox: Transmission::new(&vehicle.transmission),
            actuator: FirstOrderLag::new(vehicle.actuator.time_constant_s, dt),
            sensor: SpeedSensor::new(noise, settings.seed),
            profile,
            grounds,
            dt_s: dt,
            speed_mps: 0.0,
            omega: 0.0,
            transfer_force_n: 0.0,
            steps: 0,
            sin_pitch: 0.0,
            kin: KinematicsCache::EMPTY,
            state: VehicleState::default(),
        };
        plant.reset(settings.seed);
        Ok(plant)
    }

    /// Back to rest at the origin, first gear, actuator at 0, sensor reseeded.
    pub fn reset(&mut self, seed: u64) {
        self.reset_with_speed(seed, 0.0);
    }

    /// Like [`Plant::reset`] but rolling at `speed_mps` (wheels at zero slip, matching gear).
    pub fn reset_with_speed(&mut self, seed: u64, speed_mps: f64) {
        let v = if speed_mps.is_finite() {
            speed_mps
        } else {
            0.0
        };
        self.speed_mps = v;
        self.omega = v / self.geo.radius_m;
        self.transfer_force_n = 0.0;
        self.steps = 0;
        self.sin_pitch = 0.0;
        self.kin = KinematicsCache::EMPTY;
        self.gearbox.select_for(self.omega);
        self.actuator.reset(0.0);
        self.sensor.reseed(seed);
        let measured = self.sensor.measure(v);
        self.state = VehicleState {
            speed_mps: v,
            measured_speed_mps: measured,
            engine_rpm: self.gearbox.engine_rpm(self.omega),
            gear: (self.gearbox.gear() + 1) as f64,
            wheel_radps: self.omega,
            ..VehicleState::default()
        };
    }

    /// The state after the last step.
    pub fn state(&self) -> &VehicleState {
        &self.state
    }

    /// The terrain being driven on.
    pub fn profile(&self) -> &TerrainProfile {
        &self.profile
    }

    /// The fixed physics step [s].
    pub fn physics_dt_s(&self) -> f64 {
        self.dt_s
    }

    /// Sub-steps one control period of `control_period_s` takes: `round(period/dt)`, at least
    /// 1, at most [`MAX_SUBSTEPS`].
    pub fn substeps(&self, control_period_s: f64) -> usize {
        let n = (control_period_s / self.dt_s).round();
        if n.is_finite() && n >= 1.0 {
            (n as usize).min(MAX_SUBSTEPS)
        } else {
            1
        }
    }

    /// Holds `cmd` for one control period (n physics sub-steps) and returns the new state.
    /// No allocation, no I/O; the loop is bounded by [`MAX_SUBSTEPS`].
    pub fn step(&mut self, cmd: &PlantCommand, control_period_s: f64) -> &VehicleState {
        let n = self.substeps(control_period_s);
        let u_target = if cmd.throttle_brake.is_finite() {
            cmd.throttle_brake.clamp(-1.0, 1.0)
        } else {
            0.0
        };
        let rate_max = self.geo.max_steer_rate_radps;
        let rate = if cmd.steering_rate_radps.is_finite() {
            cmd.steering_rate_radps.clamp(-rate_max, rate_max)
        } else {
            0.0
        };
        let v_start = self.speed_mps;
        let mut slip_sum = 0.0;
        let mut sinkage_sum = 0.0;
        for _ in 0..n {
            let (slip, sinkage) = self.substep(u_target, rate);
            slip_sum += slip;
            sinkage_sum += sinkage;
        }
        let inv_n = 1.0 / n as f64;
        let s = &mut self.state;
        s.speed_mps = self.speed_mps;
        s.measured_speed_mps = self.sensor.measure(self.speed_mps);
        s.accel_mps2 = (self.speed_mps - v_start) / (n as f64 * self.dt_s);
        s.mean_slip = slip_sum * inv_n;
        s.mean_sinkage_m = sinkage_sum * inv_n;
        s.applied_u = self.actuator.value();
        s.gear = (self.gearbox.gear() + 1) as f64;
        s.wheel_radps = self.omega;
        s.pitch_rad = self.sin_pitch.asin();
        s.engine_rpm = self.gearbox.engine_rpm(self.omega);
        &self.state
    }

    /// One physics step; returns the mean slip and mean sinkage of the four wheels.
    #[inline]
    fn substep(&mut self, u_target: f64, steer_rate: f64) -> (f64, f64) {
        let g = &self.geo;
        let dt = self.dt_s;
        let u = self.actuator.step(u_target);
        let throttle = u.max(0.0);
        let brake_nm = brakes::torque_nm(g.brake_max_nm, -u);
        let v = self.speed_mps;
        let d = self.state.distance_m;

        // Terrain under each axle and the chassis pitch over the bumps.
        let d_front = d + g.cog_to_front_m;
        let d_rear = d - g.cog_to_rear_m;
        let dz = self.profile.height_m(d_front) - self.profile.height_m(d_rear);
        let hyp = (g.wheelbase_m * g.wheelbase_m + dz * dz).sqrt();
        let (sin_p, cos_p) = (dz / hyp, g.wheelbase_m / hyp);
        let ground_f = &self.grounds[self.profile.patch_index(d_front)];
        let ground_r = &self.grounds[self.profile.patch_index(d_rear)];

        // Axle loads (static + pitch-induced transfer) and the contact of one wheel per axle.
        let (load_f, load_r) = axle_loads_n(
            g.weight_n,
            g.wheelbase_m,
            g.cog_to_rear_m,
            g.cog_height_m,
            self.transfer_force_n,
            sin_p,
            cos_p,
        );
        let contact_f = ground_f.contact(0.5 * load_f);
        let contact_r = ground_r.contact(0.5 * load_r);

        // Powertrain: the engine follows the wheels through the gearbox.
        let rpm = self.gearbox.engine_rpm(self.omega);
        self.gearbox.update(rpm);
        let rpm = self.gearbox.engine_rpm(self.omega);
        let out_nm = self
            .gearbox
            .output_torque_nm(self.engine.torque_nm(rpm, throttle));

        // Wheel spin of the locked 4WD driveline, implicit in ω.
        let contacts = [contact_f, contact_r];
        let w = wheel_step(
            self.omega,
            v,
            out_nm,
            brake_nm,
            &contacts,
            g.radius_m,
            g.inertia_kgm2,
            g.slip_floor_mps,
            dt,
        );
        self.omega = w.omega_radps;

        // Vehicle speed, implicit in v, with the traction at the new wheel speed.
        let sl = regularised_slip(self.omega, g.radius_m, v, g.slip_floor_mps);
        let (hf, dhf) = contact_f.traction(sl.slip);
        let (hr, dhr) = contact_r.traction(sl.slip);
        let (rf, drf) = faded_resistance(contact_f.resistance_n, v, g.fade_mps);
        let (rr, drr) = faded_resistance(contact_r.resistance_n, v, g.fade_mps);
        let force = 2.0 * (hf - rf + hr - rr) - g.weight_n * sin_p - g.drag_coef * v * v.abs();
        let dforce_dv = 2.0 * ((dhf + dhr) * sl.d_speed - drf - drr) - 2.0 * g.drag_coef * v.abs();
        let denom = 1.0 + dt * (-dforce_dv).max(0.0) / g.mass_kg;
        let v_new = v + dt * force / g.mass_kg / denom;
        self.speed_mps = v_new;
        let accel = (v_new - v) / dt;
        self.transfer_force_n += (g.mass_kg * accel - self.transfer_force_n) * g.pitch_alpha;

        // Steering and the kinematic bicycle geometry. The trigonometry is redone only when the
        // steering angle or the heading changed (straight driving needs none of it).
        let s = &mut self.state;
        s.steer_rad = (s.steer_rad + steer_rate * dt).clamp(-g.max_steer_rad, g.max_steer_rad);
        let k = &mut self.kin;
        if s.steer_rad.to_bits() != k.steer_rad.to_bits() {
            k.steer_rad = s.steer_rad;
            k.tan_steer = s.steer_rad.tan();
            k.beta = (g.cog_to_rear_m / g.wheelbase_m * k.tan_steer).atan();
            k.sin_beta = k.beta.sin();
        }
        let heading = s.yaw_rad + k.beta;
        if heading.to_bits() != k.heading_rad.to_bits() {
            k.heading_rad = heading;
            let (sin, cos) = heading.sin_cos();
            k.heading_dir = DVec2::new(cos, sin);
        }
        // Component-wise (v·cos)·dt, the same rounding as the scalar update it replaced.
        let position = DVec2::new(s.x_m, s.y_m) + k.heading_dir * v_new * dt;
        (s.x_m, s.y_m) = (position.x, position.y);
        if g.cog_to_rear_m > 0.0 {
            s.yaw_rad += v_new * k.sin_beta / g.cog_to_rear_m * dt;
        } else {
            s.yaw_rad += v_new * k.tan_steer / g.wheelbase_m * dt;
        }
        s.slip_angle_rad = k.beta;
        s.distance_m += v_new * dt;
        self.steps += 1;
        s.time_s = self.steps as f64 * dt;
        self.sin_pitch = sin_p;
        (w.slip, 0.5 * (contact_f.sinkage_m + contact_r.sinkage_m))
    }
}
