//! # The stage runtime: hosting a DeMAIT stage as a process or in-process
//!
//! A stage is a plain value implementing [`Stage`]: it declares its inputs and outputs once
//! ([`PortDeclarations`]) and then, each time it is activated, takes its inputs and publishes its
//! outputs through a [`Context`]. It never sees iceoryx2, sockets, files or the wall clock.
//!
//! Two hosts run the same stage code with the same activation semantics:
//! * [`ipc::IpcHost`]: one OS process per stage, iceoryx2 zero-copy shared memory between them,
//!   an event-driven WaitSet loop (an idle stage sleeps in the kernel), a health heartbeat, clean
//!   exit on SIGTERM. In flight the clock is the monotonic wall clock; in simulation the
//!   simulator owns time and the host runs **lockstep** (see below).
//! * [`memory::InProcess`]: many stages in one process over an in-memory bus (no iceoryx2), for
//!   Monte Carlo campaigns and tests.
//!
//! ## Lockstep semantics (both hosts)
//! The simulator publishes a tick at simulated time `t`. Every stage then handles, in one
//! activation at `now = t`, **every input message sent before `t`** (`sent_ns < t`), in the
//! deterministic order `(sent_ns, agent, seq, stamp_ns)` per input port, and the ports in the
//! order the stage reads them. What it publishes is stamped `sent_ns = t` and becomes visible at
//! the next tick. It then acknowledges with its next timer; the simulator advances to the earliest
//! timer of anyone. Because visibility depends only on stamps, not on which process ran first,
//! one seed gives one result in either host. Tick 0 is a start barrier: stages attach all ports
//! and acknowledge without running, so no early message can miss a late subscriber.
//!
//! A tick runs only the stages with something to do (docs/ARCHITECTURE.md section 4): every
//! stage at its first tick; a stage whose [`Stage::needs_every_tick`] is true (any stage not
//! written for event-driven running) at every tick; the others only when a *waking* input holds
//! a message sent before the tick or their timer is due. A stage that polls an external link
//! ([`Stage::polls_links`]: the controller's MAVLink, the radio gateway's radio) also runs at
//! every tick, unless the master's own stage writes that link and reports it
//! ([`Stage::link_peers`]); it then runs, in addition, at the ticks where the master wrote to it
//! ([`Stage::link_writes`]: the simulator's telemetry wakes the controller). Inputs
//! declared with [`PortDeclarations::sampled_input`] (50 Hz telemetry in a 1 Hz planner) never
//! wake a stage; they are read when it runs. The process host's master learns from each
//! acknowledgement what the stage published, what it subscribes to and its timer, and wakes
//! each participant through its own event; the in-process host applies the same rule to its
//! queues, so both hosts run the same activations (`tests/tests/lockstep.rs` compares them).
#![warn(missing_docs)]

pub mod clock;
pub mod config;
pub mod health;
pub mod iox;
pub mod ipc;
pub mod link;
pub mod lockstep;
pub mod logging;
pub mod memory;
pub mod process;
pub mod stage;
pub mod team;

pub use clock::{monotonic_ns, parse_mission_epoch, realtime_unix_ns, Clock, ClockReading, EpochError, LockstepClock, WallClock};
pub use config::{load_config, ConfigError, CONFIG_EXIT_CODE};
pub use health::HealthRecorder;
pub use stage::{Context, Input, Output, PortDeclarations, PortInfo, PublishError, Stage, StageError};
