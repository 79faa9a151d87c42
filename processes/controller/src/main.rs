//! `demait-controller`: the controller stage as its own process (see `controller::stage`).

fn main() -> std::process::ExitCode {
    runtime::process::run_stage::<controller::stage::StageConfig, _>("demait-controller", |args, config, ports| {
        Ok(Box::new(controller::stage::ControllerStage::new(config, args.agent, ports)?))
    })
}
