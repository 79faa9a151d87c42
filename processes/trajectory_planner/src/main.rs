//! `demait-trajectory-planner`: the trajectory planner stage as its own process.

fn main() -> std::process::ExitCode {
    runtime::process::run_stage::<trajectory_planner::Config, _>("demait-trajectory-planner", |args, config, ports| {
        // the planner is deterministic: no RNG, so `--seed` has nothing to seed
        Ok(Box::new(trajectory_planner::stage::TrajectoryPlannerStage::new(config, args.agent, ports)?))
    })
}
