//! The paper's two baseline waypoint planners (section 5.1), swappable with the MI waypoint
//! stage: [`raster`] scanning and the [`clustering`] method (Bourne et al. 2019). Both are plain
//! structs (time in as `now_ns`, no clock, no I/O, no random numbers); [`stage`] adapts them to
//! the runtime so that either publishes `Waypoints` on the robot's `waypoints` service like the
//! MI stage. Binaries: `demait-raster-planner`, `demait-clustering-planner`.
#![warn(missing_docs)]

pub mod clustering;
pub mod hungarian;
pub mod kmeans;
pub mod raster;
pub mod route;
pub mod stage;
