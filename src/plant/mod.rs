//! Vehicle plant simulator: longitudinal dynamics with wheel spin, powertrain, brakes, actuator lag; `terrain` holds the wheel-soil models.
