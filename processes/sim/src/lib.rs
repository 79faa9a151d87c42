//! The simulated world of DeMAIT-rs: plumes, quadrotors, the emulated PX4 autopilot, gas
//! sensors and the inter-agent radio channel, as plain structs driven by `now_ns`.
//!
//! Nothing here touches processes, iceoryx2, sockets, files or the wall clock: the simulator
//! process (`src/main.rs`) owns a [`world::World`] and moves bytes between it and the stages.
//! All randomness comes from seeded `ChaCha8Rng`s, so one seed gives one world.
#![warn(missing_docs)]

pub mod quadrotor;
pub mod plume;
pub mod autopilot;
pub mod geo;
pub mod bench;
pub mod radio;
pub mod sensors;
pub mod world;
