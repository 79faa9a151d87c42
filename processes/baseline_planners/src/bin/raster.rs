//! `demait-raster-planner`: the raster-scanning baseline as its own process.

use baseline_planners::{raster, stage::RasterStage};

fn main() -> std::process::ExitCode {
    runtime::process::run_stage::<raster::Config, _>("demait-raster-planner", |args, config, ports| {
        Ok(Box::new(RasterStage::new(config, args.agent, ports)?))
    })
}
