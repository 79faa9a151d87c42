//! Print `radio_gateway::bench::bench_json` (the figures of `demait bench radio --json`).
fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    println!("{}", radio_gateway::bench::bench_json(quick));
}
