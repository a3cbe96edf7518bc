//! Nonlinear MPC: OCP definition, RTI and SQP on clarabel.
