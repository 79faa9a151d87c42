//! `demait-clustering-planner` (being written).
fn main() -> std::process::ExitCode {
    std::process::ExitCode::from(3)
}
