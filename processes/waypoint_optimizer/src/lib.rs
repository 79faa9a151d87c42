//! DeMAIT waypoint stage (paper section 4.3.1–4.3.4): the pairwise-distance approximation of
//! mutual information (eq 16–17) over a clustered belief, its analytic gradient (eq 18–21), and
//! the NLopt solve of eq 23 for T informative waypoints per robot of the team.
//!
//! * [`likelihood`]: the planning likelihoods (Poisson chemical sensor of eq 15; Gaussian range
//!   and bearing sensors for Fig 4) behind the [`likelihood::Likelihood`] trait.
//! * [`mutual_information`]: eq 17 and its gradient, cached and parallel (eq 22).
//! * [`optimizer`]: [`optimizer::WaypointOptimizer`], eq 23.
//! * [`stage`]: the runtime stage (messages ⇄ optimizer, f_p timer, compute-time model).
//! * [`tool`]: the offline `demait tool mi` / `demait tool infomap` functions.
//! * [`bench`]: `demait bench mi --json`.
#![warn(missing_docs)]

pub mod bench;
pub mod likelihood;
pub mod mutual_information;
pub mod optimizer;
pub mod stage;
pub mod tool;

pub use likelihood::{GaussianBearing, GaussianRange, Likelihood, PoissonChemical, SensorModel};
pub use mutual_information::{mutual_information, mutual_information_and_gradient, ClusterBelief, Workspace};
pub use optimizer::{AgentId, Config, OptimizerAlgorithm, Plan, PlanError, Teammate, WaypointOptimizer};
