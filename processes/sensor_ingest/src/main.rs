//! `demait-sensor-ingest`: the sensor ingest stage as its own process.

fn main() -> std::process::ExitCode {
    runtime::process::run_stage::<sensor_ingest::Config, _>("demait-sensor-ingest", |args, config, ports| {
        Ok(Box::new(sensor_ingest::stage::SensorIngestStage::new(config, args.agent, args.lockstep, ports)?))
    })
}
