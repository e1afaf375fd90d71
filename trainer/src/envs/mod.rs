//! Environments simulated in Rust, for checks that need no Python: gymnasium's Pendulum-v1.

pub mod pendulum;
