//! `cargo xtask cuda-build`: the `cuda` feature built on a machine without a GPU or a CUDA
//! toolkit. The compiler and libraries come from NVIDIA's PyPI wheels, installed once into a
//! virtual environment under `target/` (pinned to CUDA 13.0: cudarc 0.19 knows CUDA up to
//! 13.4, and a 13.x driver runs 13.0's PTX). Three things the wheels lack are made here, in
//! the environment's `nvidia/cu13/lib`:
//! - the unversioned `lib*.so` names the linker asks for (links to the wheels' `.so.13`);
//! - `libcuda.so`, the driver library, which comes with a GPU's driver and never with a
//!   toolkit wheel: a stub with the soname `libcuda.so.1` that defines every driver function
//!   cudarc declares (each returns CUDA_ERROR_UNKNOWN), as the toolkit's own `stubs/libcuda.so`
//!   does, so that the binaries link; on a GPU machine the real driver's `libcuda.so.1` is
//!   loaded instead.
//!
//! Then `advent-cli` and every test binary (both in release) are built with `--features cuda` for
//! the chosen compute capability (Hopper, sm_90, by default) into their own target folder,
//! so the CPU build's artifacts stay as they are. At run time the binaries need
//! `libcublas.so.13`, `libcublasLt.so.13`, `libcurand.so.10`, `libnvrtc.so.13` and
//! `libcudart.so.13` on the library path (a PyTorch with CUDA 13 carries them).

use std::path::{Path, PathBuf};
use std::process::Command;

use anyhow::{bail, Context, Result};

use crate::run_command;

/// The wheels of the environment, pinned to one CUDA release.
pub const WHEELS: [&str; 8] = [
    "nvidia-cuda-nvcc==13.0.*",
    "nvidia-cuda-cccl==13.0.*",
    "nvidia-cuda-crt==13.0.*",
    "nvidia-nvvm==13.0.*",
    "nvidia-cuda-runtime==13.0.*",
    "nvidia-cuda-nvrtc==13.0.*",
    "nvidia-cublas==13.0.*",
    "nvidia-curand==10.4.0.*",
];

/// The libraries the link needs by their unversioned names, with the wheels' file names.
const LIBS: [(&str, &str); 5] = [
    ("libcudart.so", "libcudart.so.13"),
    ("libcublas.so", "libcublas.so.13"),
    ("libcublasLt.so", "libcublasLt.so.13"),
    ("libcurand.so", "libcurand.so.10"),
    ("libnvrtc.so", "libnvrtc.so.13"),
];

/// Every workspace crate with a `cuda` feature.
const CUDA_CRATES: [&str; 7] =
    ["advent-nn", "advent-models", "advent-lsm", "advent-unfold", "advent-data", "advent-train", "advent-cli"];

/// What `cargo xtask cuda-build` does.
#[derive(Debug, Clone)]
pub struct CudaOptions {
    /// The virtual environment with the CUDA wheels (made when missing).
    pub venv: PathBuf,
    /// The target folder of the CUDA build.
    pub target_dir: PathBuf,
    /// The GPU's compute capability, e.g. 90 for Hopper.
    pub compute_cap: u32,
    /// Also build the test binaries (`cargo test --release --no-run`, reusing the release
    /// build's dependencies).
    pub tests: bool,
}

/// The environment's CUDA root (`.../site-packages/nvidia/cu13`), making the environment
/// first, or installing the wheels again when the set of [`WHEELS`] it was made with (its
/// `advent-wheels.txt`) is not this one.
pub fn toolkit(venv: &Path) -> Result<PathBuf> {
    let stamp = venv.join("advent-wheels.txt");
    let want = WHEELS.join("\n");
    if std::fs::read_to_string(&stamp).ok().as_deref() != Some(want.as_str()) {
        eprintln!("cuda-build: installing {} into {}", WHEELS.join(" "), venv.display());
        if !venv.join("bin/pip").is_file() {
            run_command(Command::new("python3").args(["-m", "venv"]).arg(venv), "python3 -m venv")?;
        }
        let mut pip = Command::new(venv.join("bin/pip"));
        run_command(pip.args(["install", "--quiet"]).args(WHEELS), "pip install of the CUDA wheels")?;
        std::fs::write(&stamp, &want)?;
    }
    let lib = std::fs::read_dir(venv.join("lib")).with_context(|| format!("reading {}", venv.join("lib").display()))?;
    lib.flatten()
        .map(|e| e.path().join("site-packages/nvidia/cu13"))
        .find(|p| p.join("bin/nvcc").is_file())
        .with_context(|| format!("no nvidia/cu13/bin/nvcc in {}", venv.display()))
}

/// The names of the driver functions cudarc links against: every `fn cu…(` declared in an
/// `extern "C"` block of its `driver/sys/mod.rs`.
pub fn driver_symbols(bindings: &str) -> Vec<String> {
    let mut names: Vec<String> = bindings
        .lines()
        .filter_map(|l| {
            let rest = l.trim_start().strip_prefix("fn cu")?;
            let end = rest.find('(')?;
            let name = &rest[..end];
            name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_').then(|| format!("cu{name}"))
        })
        .collect();
    names.sort();
    names.dedup();
    names
}

/// The stub driver library's C source: each name a function returning CUDA_ERROR_UNKNOWN.
pub fn stub_source(names: &[String]) -> String {
    let mut c = String::from("/* Made by cargo xtask cuda-build: a link-time stand-in for the driver. */\n");
    for n in names {
        c += &format!("int {n}(void) {{ return 999; }}\n");
    }
    c
}

/// cudarc's `src/driver/sys/mod.rs`, found through `cargo metadata` with the CUDA features.
fn cudarc_bindings(features: &str) -> Result<PathBuf> {
    let out = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
        .args(["metadata", "--format-version", "1", "--features", features])
        .output()
        .context("could not run cargo metadata")?;
    if !out.status.success() {
        bail!("cargo metadata failed: {}", String::from_utf8_lossy(&out.stderr));
    }
    let meta: serde_json::Value = serde_json::from_slice(&out.stdout).context("cargo metadata's output")?;
    let manifest = meta["packages"]
        .as_array()
        .and_then(|ps| ps.iter().find(|p| p["name"] == "cudarc"))
        .and_then(|p| p["manifest_path"].as_str())
        .context("cudarc is not among the dependencies of the cuda feature")?;
    let path = Path::new(manifest).with_file_name("src/driver/sys/mod.rs");
    if !path.is_file() {
        bail!("{} is missing (run `cargo fetch`)", path.display());
    }
    Ok(path)
}

/// Links the unversioned library names and writes the stub `libcuda.so` into `lib`.
fn prepare_libs(lib: &Path, bindings: &Path, work: &Path) -> Result<()> {
    for (name, file) in LIBS {
        let (link, target) = (lib.join(name), lib.join(file));
        if !target.is_file() {
            bail!("{} is missing from the CUDA wheels", target.display());
        }
        if !link.exists() {
            std::os::unix::fs::symlink(file, &link).with_context(|| format!("linking {}", link.display()))?;
        }
    }
    let text = std::fs::read_to_string(bindings).with_context(|| format!("reading {}", bindings.display()))?;
    let names = driver_symbols(&text);
    if names.len() < 100 {
        bail!("found only {} driver functions in {}", names.len(), bindings.display());
    }
    std::fs::create_dir_all(work)?;
    let src = work.join("libcuda_stub.c");
    std::fs::write(&src, stub_source(&names))?;
    run_command(
        Command::new("cc")
            .args(["-shared", "-fPIC", "-Wl,-soname,libcuda.so.1", "-o"])
            .arg(lib.join("libcuda.so"))
            .arg(&src),
        "cc (the stub libcuda.so)",
    )?;
    eprintln!("cuda-build: stub libcuda.so with {} driver functions", names.len());
    Ok(())
}

/// `cargo xtask cuda-build`.
pub fn cuda_build(opts: &CudaOptions) -> Result<()> {
    // Absolute: build scripts run in their crates' folders.
    let root = toolkit(&opts.venv)?.canonicalize()?;
    let features: String = CUDA_CRATES.map(|c| format!("{c}/cuda")).join(",");
    prepare_libs(&root.join("lib"), &cudarc_bindings(&features)?, &opts.target_dir.join("stub"))?;
    let path = format!("{}:{}", root.join("bin").display(), std::env::var("PATH").unwrap_or_default());
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let env = |c: &mut Command| {
        c.env("PATH", &path)
            .env("CUDA_ROOT", &root)
            .env("CUDA_COMPUTE_CAP", opts.compute_cap.to_string())
            .arg("--target-dir")
            .arg(&opts.target_dir);
    };
    let mut build = Command::new(&cargo);
    build.args(["build", "--release", "--locked", "-p", "advent-cli", "--features", "cuda"]);
    env(&mut build);
    run_command(&mut build, "cargo build --features cuda")?;
    if opts.tests {
        let mut tests = Command::new(&cargo);
        tests.args(["test", "--release", "--workspace", "--locked", "--no-run", "--features", &features]);
        env(&mut tests);
        run_command(&mut tests, "cargo test --no-run --features cuda")?;
    }
    eprintln!(
        "cuda-build: {} (sm_{}); test binaries in {}; at run time put the CUDA 13 libraries \
         (libcublas.so.13, libcublasLt.so.13, libcurand.so.10, libnvrtc.so.13, libcudart.so.13) on LD_LIBRARY_PATH",
        opts.target_dir.join("release/advent-cli").display(),
        opts.compute_cap,
        opts.target_dir.join("release/deps").display()
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The declarations of cudarc's linked bindings, in their layout: only the names inside
    /// `extern "C"` blocks count, each once, and a wrapper's `pub unsafe fn` does not.
    #[test]
    fn driver_symbols_are_the_extern_declarations() {
        let text = "pub unsafe fn cuInit(Flags: c_uint) -> CUresult {\n    extern \"C\" {\n        fn cuInit(Flags: \
                    c_uint) -> CUresult;\n    }\n}\n    extern \"C\" {\n        fn cuMemAlloc_v2(p: *mut u64, n: \
                    usize) -> CUresult;\n        fn cuInit(Flags: c_uint) -> CUresult;\n    }\n        fn \
                    notcuda(x: u8);\n";
        assert_eq!(driver_symbols(text), ["cuInit", "cuMemAlloc_v2"]);
        let c = stub_source(&driver_symbols(text));
        assert!(c.contains("int cuInit(void) { return 999; }") && c.contains("int cuMemAlloc_v2(void)"), "{c}");
    }
}
