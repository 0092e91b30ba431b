//! Prints the vector levels this machine can run the workspace's kernels at, and the one they
//! run at here (`ADVENT_SIMD` included): `cargo run -p advent-simd --example levels`.
//! `cargo xtask test-avx512` runs it inside its emulated machine and reads its `available:`
//! line (the names of `Level::name`) to confirm that the AVX-512 level was there for the
//! tests: keep that line's form.

fn main() {
    let names: Vec<&str> = advent_simd::available().into_iter().map(|l| l.name()).collect();
    println!("available: {}", names.join(" "));
    println!("kernels run at: {}", advent_simd::current_name());
}
