//! `demait-clustering-planner`: the clustering baseline as its own process.

use baseline_planners::{clustering, stage::ClusteringStage};

fn main() -> std::process::ExitCode {
    runtime::process::run_stage::<clustering::Config, _>("demait-clustering-planner", |args, config, ports| {
        Ok(Box::new(ClusteringStage::new(config, args.agent, ports)?))
    })
}
