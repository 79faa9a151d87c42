//! `demait-estimator`: the particle filter of one robot as its own process.
fn main() -> std::process::ExitCode {
    runtime::process::run_stage::<estimator::stage::StageConfig, _>("demait-estimator", |args, config, ports| {
        Ok(Box::new(estimator::stage::EstimatorStage::new(config, args.agent, args.seed, ports)?))
    })
}
