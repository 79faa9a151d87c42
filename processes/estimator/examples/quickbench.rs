fn main() {
    println!("{}", serde_json::to_string_pretty(&estimator::bench::bench_json(true)).unwrap());
}
