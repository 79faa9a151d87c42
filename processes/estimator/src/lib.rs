//! The DeMAIT estimator: a decentralized particle filter over the eight source terms
//! α = [x_s, y_s, z_s, Q, v, θ, D, τ] (Bourne et al. 2020, section 4.2, eq 1–14).
//!
//! A plain struct ([`ParticleFilter`]): observations are queued with
//! [`ParticleFilter::push_observation`] and folded as one batch by [`ParticleFilter::update`];
//! time comes in as `now_ns`, randomness from a seeded ChaCha8 generator owned by the filter.
//! The plume and sensor equations are those of the `gas_model` crate.
//!
//! One update, in order: eq 12 log-likelihood of every queued observation (own and received,
//! however many; the count distributed as the configured [`CountModel`], the negative binomial
//! by default, eq 12's Poisson as an option), eq 3 weights, posterior mean (eq 4), per-term std, MLE (eq 5), ESS (eq 13) and
//! systematic resampling when ESS ≤ n_p/2, eq 7 prediction, LLEs (eq 6) for belief sharing (eq 14).
#![warn(missing_docs)]

pub mod belief_state;
pub mod bench;
pub mod config;
pub mod filter;
pub mod kmeans;
pub mod likelihood;
pub mod normal;
pub mod observation;
pub mod resample;
pub mod scenario;
pub mod snapshot;
pub mod stage;
pub mod tool;

pub use config::{Config, ConfigError, LocationTermMode, PriorRanges, RandomWalk, SensorConfig};
pub use filter::{Counters, Estimate, ParticleFilter, ShareError, UpdateOutput};
pub use kmeans::{ClusterFeatures, ClusteredBelief};
pub use likelihood::CountModel;
pub use observation::{Observation, RejectReason, SensorKind};
pub use snapshot::{FilterSnapshot, RestoreError};

/// Largest n_p, n_cp and team size: the capacities of the `Belief` and `ClusteredBelief`
/// messages and the agent-id range, taken from `ipc_types` so the filter can never hold more than
/// a message carries.
pub use ipc_types::{MAX_AGENTS, MAX_CLUSTERS, MAX_PARTICLES};
// The filter's α and the messages' α are the same eight terms.
const _: () = assert!(gas_model::SOURCE_TERM_COUNT == ipc_types::SOURCE_TERMS);
/// Observations that can wait between two updates. 256: a 10-robot team with both sensors at
/// their default rates (2 Hz + 0.5 Hz) produces 25 per second, so this holds 10 s of backlog.
pub const MAX_QUEUED_OBSERVATIONS: usize = 256;
/// Most observations a filter keeps to rebuild a collapsed belief (`config::Recovery`). 1024:
/// about 80 s of a five-robot team's samples; 88 bytes each in the belief snapshot.
pub const MAX_EVIDENCE_OBSERVATIONS: usize = 1024;
/// Number of (agent, sensor) sources tracked for deduplication and eq 11.
pub const SOURCE_COUNT: usize = MAX_AGENTS * observation::SENSOR_KIND_COUNT;
