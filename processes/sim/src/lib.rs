//! The simulated world of DeMAIT-rs: plumes, quadrotors, the emulated PX4 autopilot, gas
//! sensors and the inter-agent radio channel, as plain structs driven by `now_ns`.
//!
//! Nothing in the world touches processes, iceoryx2, sockets, files or the wall clock: the
//! simulator stage ([`stage::SimStage`]) owns a [`world::World`] and moves bytes between it and
//! the other stages through injected links, and the process (`src/main.rs`) hosts that stage as
//! the lockstep master. ([`scenario_from_file`] is the one file reader, for the process.)
//! All randomness comes from seeded `ChaCha8Rng`s, so one seed gives one world.
#![warn(missing_docs)]

pub mod autopilot;
pub mod bench;
pub mod geo;
pub mod plume;
pub mod quadrotor;
pub mod radio;
pub mod sensors;
pub mod stage;
pub mod testing;
pub mod world;

pub use world::{scenario_from_file, Scenario, ScenarioFileError};
