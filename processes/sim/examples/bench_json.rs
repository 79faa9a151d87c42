//! Prints `sim::bench::bench_json` (run with `--release`; pass `--quick` for the short version).
fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let v = sim::bench::bench_json(quick);
    match serde_json::to_string_pretty(&v) {
        Ok(s) => println!("{s}"),
        Err(e) => eprintln!("{e}"),
    }
}
