//! A small test stage process: `demait-test-stage --role source|relay|sink [stage args]`.
//! The role comes from `DEMAIT_TEST_ROLE` so the common stage arguments stay those of every stage.

use std::process::ExitCode;

fn main() -> ExitCode {
    let role = std::env::var("DEMAIT_TEST_ROLE").unwrap_or_default();
    runtime::process::run_stage::<demait_tests::TestStageConfig, _>("demait-test-stage", move |_args, config, ports| {
        demait_tests::build(&role, &config, ports).ok_or_else(|| format!("unknown DEMAIT_TEST_ROLE {role:?}").into())
    })
}
