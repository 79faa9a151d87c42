//! Benchmark figures.
