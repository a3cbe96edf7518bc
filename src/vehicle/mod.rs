//! The controller's vehicle model: kinematic bicycle f and augmented f_a, RK4 discretisation, Jacobians.
