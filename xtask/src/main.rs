//! `cargo xtask`: project automation that is not part of any library.
//!
//! Tasks run other tools (cargo, `advent-cli`) as subprocesses; xtask itself holds no
//! model, data or training code. The ablation grid (`cargo xtask ablate`) lands with the
//! training engine; until then the only task is `ci`, which runs what `.ci/run` runs.

use std::process::Command;

fn main() -> anyhow::Result<()> {
    let task = std::env::args().nth(1);
    match task.as_deref() {
        Some("ci") => {
            let status = Command::new(env!("CARGO")).args(["test", "--workspace", "--locked"]).status()?;
            anyhow::ensure!(status.success(), "cargo test failed");
            Ok(())
        }
        Some(other) => anyhow::bail!("unknown task `{other}`; available: ci"),
        None => {
            eprintln!("usage: cargo xtask <task>\n\ntasks:\n  ci    run the test suite as CI does");
            Ok(())
        }
    }
}
