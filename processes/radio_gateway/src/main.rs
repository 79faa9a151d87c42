//! `demait-radio-gateway`: the radio gateway stage as its own process.

fn main() -> std::process::ExitCode {
    runtime::process::run_stage::<radio_gateway::stage::StageConfig, _>("demait-radio-gateway", |args, config, ports| {
        Ok(Box::new(radio_gateway::stage::RadioGatewayStage::new(config, args.agent, ports)?))
    })
}
