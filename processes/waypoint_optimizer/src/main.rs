//! `demait-waypoint-optimizer`: the MI waypoint stage as its own process.

use waypoint_optimizer::stage::{ComputeTimeModel, StageConfig, WaypointOptimizerStage};

fn main() -> std::process::ExitCode {
    runtime::process::run_stage::<StageConfig, _>("demait-waypoint-optimizer", |args, config, ports| {
        if args.lockstep && config.compute_time_model == ComputeTimeModel::Measured {
            tracing::warn!("compute_time_model = \"measured\" under --lockstep: outputs depend on wall time");
        }
        Ok(Box::new(WaypointOptimizerStage::new(config, args.agent, ports)?))
    })
}
