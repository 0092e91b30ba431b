//! `cargo xtask test-avx512`: the tests that hold our kernels to each vector level, run on an
//! emulated AVX-512 CPU, so that a machine without AVX-512 can test the AVX-512 path itself
//! (its instructions, not only its lane widths, which `Level::Emulated512` covers in the
//! ordinary test run).
//!
//! The emulator is Bochs (Debian's 2.7), as a Skylake-X: QEMU's TCG, user mode or system,
//! emulates no AVX-512. Bochs boots a Linux kernel (Debian's, fetched with `apt-get download`
//! unless `--kernel` names one) from an ISO image with an initramfs that holds busybox, the
//! test binaries with the shared libraries `ldd` names, and an `/init` script that runs them
//! and powers the machine off. The guest's serial console is a file, read as it grows: the
//! tests' lines are echoed, and the run passes when the probe (advent-simd's `levels`
//! example) reports `avx512` and every binary exits 0.
//!
//! The kernel's command line carries `clearcpuid=` for PKU, OSPKE, XSAVEC and XSAVES. Bochs
//! 2.7 reports a compacted XSAVE size where Linux expects the standard one (and, as a Tiger
//! Lake, the protection-key state's size as 0), and Linux then turns XSAVE off: no AVX at
//! all, on the Skylake-X model too. Without those features the kernel saves the AVX-512
//! state in the standard format. The Tiger Lake model then hangs bookworm's 6.1 kernel early
//! in boot anyway, so the default is the Skylake-X model, which boots it.
//!
//! Emulation is slow, so the guest runs only the level tests and advent-unfold's quicker
//! kernel tests ([`BINARIES`]).

use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};

use crate::run_command;

/// What `cargo xtask test-avx512` does.
#[derive(Debug, Clone)]
pub struct Avx512Options {
    /// The working folder: the kernel, the initramfs, the ISO image, Bochs' config, log and
    /// the guest's serial output.
    pub work: PathBuf,
    /// A Linux kernel image (bzImage) to boot; `None`: Debian's, through `apt-get download`.
    pub kernel: Option<PathBuf>,
    /// Bochs' CPU model.
    pub cpu: String,
    /// The longest the emulation may run, in seconds.
    pub timeout_s: u64,
}

/// One binary the guest runs, by cargo's package and target names and target kind.
struct Binary {
    package: &'static str,
    kind: &'static str,
    target: &'static str,
}

/// The probe (an example, run without arguments), then the level tests: advent-simd's,
/// advent-nn's and advent-unfold's `tests/simd.rs` hold the kernels to every level; in the
/// guest the best level is AVX-512, so advent-unfold's unit tests and its fused-op and
/// Bhattacharyya tests (against the portable composition, f64 and finite differences) run
/// its kernels there too. Its slower suites (`contrast`, `unfold`) stay out: seconds
/// natively are minutes emulated.
const BINARIES: [Binary; 7] = [
    Binary { package: "advent-simd", kind: "example", target: "levels" },
    Binary { package: "advent-simd", kind: "lib", target: "advent_simd" },
    Binary { package: "advent-nn", kind: "test", target: "simd" },
    Binary { package: "advent-unfold", kind: "test", target: "simd" },
    Binary { package: "advent-unfold", kind: "lib", target: "advent_unfold" },
    Binary { package: "advent-unfold", kind: "test", target: "fused" },
    Binary { package: "advent-unfold", kind: "test", target: "bd" },
];

/// The boot loader the ISO image carries, in Debian's places.
const ISOLINUX: &str = "/usr/lib/ISOLINUX/isolinux.bin";
const LDLINUX: &str = "/usr/lib/syslinux/modules/bios/ldlinux.c32";
/// The emulated machine's BIOS and VGA BIOS.
const BIOS: &str = "/usr/share/bochs/BIOS-bochs-latest";
const VGABIOS: &str = "/usr/share/vgabios/vgabios.bin";

/// The files the run needs from the host, with the Debian package that has each.
const HOST_FILES: [(&str, &str); 4] =
    [(ISOLINUX, "isolinux"), (LDLINUX, "syslinux-common"), (BIOS, "bochsbios"), (VGABIOS, "vgabios")];

/// The kernel's command line (see the module's doc for `clearcpuid`: PKU, OSPKE, XSAVEC and
/// XSAVES by their bit numbers, which Linux 6.1 takes where later kernels also take names).
const CMDLINE: &str = "console=ttyS0,115200 loglevel=3 mitigations=off clearcpuid=515,516,321,323 \
                       nokaslr tsc=reliable no_timer_check rdinit=/init";

/// The initramfs' top-level folders: busybox's links, the mount points, the test binaries.
const TOP_DIRS: [&str; 6] = ["bin", "dev", "proc", "sys", "tmp", "t"];

/// A binary the guest runs: its name in the initramfs' `/t` and its arguments.
pub type GuestRun = (String, Vec<String>);

/// The lines the guest's `/init` writes around each binary's output and at the end.
const BEGIN: &str = "ADVENT-BEGIN ";
const END: &str = "ADVENT-END ";
const DONE: &str = "ADVENT-DONE";

/// A tool on PATH, or an error naming the Debian package that has it.
fn need_tool(tool: &str, package: &str) -> Result<()> {
    let found =
        std::env::var_os("PATH").map(|p| std::env::split_paths(&p).any(|d| d.join(tool).is_file())).unwrap_or(false);
    if !found {
        bail!("test-avx512 needs `{tool}` (Debian: apt-get install {package})");
    }
    Ok(())
}

/// The executables of [`BINARIES`], in that order, built by one `cargo test --no-run`.
fn build_binaries() -> Result<Vec<PathBuf>> {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let mut cmd = Command::new(cargo);
    cmd.args(["test", "--locked", "--no-run", "--message-format=json"]);
    for p in ["advent-simd", "advent-nn", "advent-unfold"] {
        cmd.args(["-p", p]);
    }
    let out = cmd.stderr(Stdio::inherit()).output().context("could not run cargo test --no-run")?;
    if !out.status.success() {
        bail!("cargo test --no-run failed ({})", out.status);
    }
    let text = String::from_utf8_lossy(&out.stdout);
    let artifacts: Vec<serde_json::Value> = text
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        .filter(|m| m["reason"] == "compiler-artifact" && m["executable"].is_string())
        .collect();
    BINARIES
        .iter()
        .map(|b| {
            artifacts
                .iter()
                .find(|m| {
                    package_name(m["package_id"].as_str().unwrap_or("")) == b.package
                        && m["target"]["name"] == b.target
                        && m["target"]["kind"].as_array().is_some_and(|k| k.iter().any(|k| k == b.kind))
                })
                .and_then(|m| m["executable"].as_str())
                .map(PathBuf::from)
                .with_context(|| format!("cargo built no {} `{}` of {}", b.kind, b.target, b.package))
        })
        .collect()
}

/// The package's name in a cargo package id: `path+file:///…/advent-nn#0.1.0` (a path
/// dependency, its folder named as the package) or `registry+…#name@0.1.0`.
pub fn package_name(id: &str) -> &str {
    let (head, tail) = id.rsplit_once('#').unwrap_or(("", id));
    match tail.split_once('@') {
        Some((name, _)) => name,
        None => head.rsplit('/').next().unwrap_or(head),
    }
}

/// The shared libraries `ldd` names for `elf`, the dynamic loader among them; none for a
/// static executable.
fn shared_libs(elf: &Path) -> Result<Vec<PathBuf>> {
    let out = Command::new("ldd").arg(elf).output().context("could not run ldd")?;
    let text = String::from_utf8_lossy(&out.stdout);
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        if text.contains("not a dynamic executable") || err.contains("not a dynamic executable") {
            return Ok(Vec::new());
        }
        bail!("ldd {} failed: {err}", elf.display());
    }
    parse_ldd(&text).with_context(|| format!("ldd {}", elf.display()))
}

/// The paths in `ldd`'s output: `name => /path (0x…)`, and the loader's `/path (0x…)` or
/// `/path => /resolved (0x…)` (both paths kept: the binaries ask for the first); a
/// `name => not found` is an error.
pub fn parse_ldd(text: &str) -> Result<Vec<PathBuf>> {
    let mut libs = Vec::new();
    for line in text.lines().map(str::trim) {
        let (name, path) = match line.split_once("=>") {
            Some((name, rest)) => {
                let rest = rest.trim();
                if rest.starts_with("not found") {
                    bail!("{} not found", name.trim());
                }
                (name.trim(), rest.split_whitespace().next().unwrap_or(""))
            }
            None => ("", line.split_whitespace().next().unwrap_or("")),
        };
        for p in [name, path] {
            if p.starts_with('/') {
                libs.push(PathBuf::from(p));
            }
        }
    }
    Ok(libs)
}

/// An initramfs in the "newc" cpio format the kernel unpacks: directories, then files, each
/// with its mode, then the trailer. Uncompressed, which the kernel takes as it is.
#[derive(Default)]
pub struct Cpio {
    data: Vec<u8>,
    ino: u32,
}

impl Cpio {
    /// One entry: `name` without a leading `/`, `mode` with its file-type bits.
    fn entry(&mut self, name: &str, mode: u32, body: &[u8]) -> Result<()> {
        let size =
            u32::try_from(body.len()).with_context(|| format!("{name}: {} bytes, over newc's 4 GiB", body.len()))?;
        self.ino += 1;
        let fields = [self.ino, mode, 0, 0, 1, 0, size, 0, 0, 0, 0, name.len() as u32 + 1, 0];
        self.data.extend_from_slice(b"070701");
        for f in fields {
            self.data.extend_from_slice(format!("{f:08X}").as_bytes());
        }
        self.data.extend_from_slice(name.as_bytes());
        self.data.push(0);
        self.pad();
        self.data.extend_from_slice(body);
        self.pad();
        Ok(())
    }

    fn pad(&mut self) {
        while !self.data.len().is_multiple_of(4) {
            self.data.push(0);
        }
    }

    /// A directory (its parents must come first).
    pub fn dir(&mut self, name: &str) -> Result<()> {
        self.entry(name, 0o040755, &[])
    }

    /// A regular file.
    pub fn file(&mut self, name: &str, mode: u32, body: &[u8]) -> Result<()> {
        self.entry(name, 0o100000 | mode, body)
    }

    /// The archive, with its trailer.
    pub fn finish(mut self) -> Vec<u8> {
        // An empty body always fits.
        let _ = self.entry("TRAILER!!!", 0, &[]);
        self.data
    }
}

/// The guest's `/init`: the probe, then each test binary between [`BEGIN`] and [`END`]
/// lines (with its exit status), then [`DONE`] and power-off.
pub fn init_script(runs: &[GuestRun]) -> String {
    let mut s = String::from(
        "#!/bin/busybox sh\n/bin/busybox --install -s /bin\nmount -t proc proc /proc\nmount -t devtmpfs dev /dev\n\
         cd /t\n",
    );
    for (name, args) in runs {
        s += &format!("echo '{BEGIN}{name}'\n./{name} {}\necho \"{END}{name} $?\"\n", args.join(" "));
    }
    // The serial port drains after `echo` returns: a pause, so that power-off cuts nothing.
    s += &format!("echo '{DONE}'\nsleep 2\npoweroff -f\n");
    s
}

/// The outcome of the guest's run, read off its serial output.
#[derive(Debug, PartialEq)]
pub struct Outcome {
    /// Each binary's name with its exit status, in order.
    pub exits: Vec<(String, i32)>,
    /// The probe's `available:` line.
    pub available: Option<String>,
    /// Whether `/init` reached its end.
    pub done: bool,
    /// The binary that began and has not ended, if any.
    pub running: Option<String>,
}

/// Reads [`Outcome`] off the serial console's text.
pub fn read_outcome(serial: &str) -> Outcome {
    let mut out = Outcome { exits: Vec::new(), available: None, done: false, running: None };
    for line in serial.lines().map(|l| l.trim_end_matches('\r')) {
        if let Some(name) = line.strip_prefix(BEGIN) {
            out.running = Some(name.trim().to_string());
        } else if let Some(rest) = line.strip_prefix(END) {
            if let Some((name, rc)) = rest.rsplit_once(' ') {
                out.exits.push((name.to_string(), rc.trim().parse().unwrap_or(-1)));
                out.running = None;
            }
        } else if let Some(rest) = line.strip_prefix("available: ") {
            out.available.get_or_insert_with(|| rest.to_string());
        } else if line == DONE {
            out.done = true;
        }
    }
    out
}

/// Debian's current amd64 kernel image, downloaded and unpacked into `work/kernel`.
fn debian_kernel(work: &Path) -> Result<PathBuf> {
    need_tool("apt-get", "apt")?;
    let dir = work.join("kernel");
    let find = |dir: &Path| -> Option<PathBuf> {
        let boot = std::fs::read_dir(dir.join("boot")).ok()?;
        boot.flatten()
            .map(|e| e.path())
            .find(|p| p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("vmlinuz-")))
    };
    if let Some(k) = find(&dir) {
        return Ok(k);
    }
    let deps = Command::new("apt-cache")
        .args(["depends", "linux-image-amd64"])
        .output()
        .context("could not run apt-cache depends linux-image-amd64")?;
    if !deps.status.success() {
        bail!("apt-cache depends linux-image-amd64 failed: {}", String::from_utf8_lossy(&deps.stderr));
    }
    let deps = String::from_utf8_lossy(&deps.stdout);
    let pkg = deps
        .lines()
        .filter_map(|l| l.trim().strip_prefix("Depends: "))
        .find(|p| p.starts_with("linux-image-"))
        .context("apt-cache depends linux-image-amd64 names no linux-image package")?
        .to_string();
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    eprintln!("test-avx512: downloading {pkg}");
    run_command(
        Command::new("apt-get").args(["download", "-q", &pkg]).current_dir(&dir),
        &format!("apt-get download {pkg}"),
    )?;
    let deb = std::fs::read_dir(&dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .flatten()
        .map(|e| e.path())
        .find(|p| p.extension().is_some_and(|e| e == "deb"))
        .with_context(|| format!("apt-get download left no .deb in {}", dir.display()))?;
    run_command(Command::new("dpkg-deb").arg("-x").arg(&deb).arg(&dir), &format!("dpkg-deb -x {}", deb.display()))?;
    find(&dir).with_context(|| format!("no boot/vmlinuz-* in {}", deb.display()))
}

/// The bytes of `elf` without its debug sections (`strip --strip-debug`), or as it is where
/// binutils' `strip` is missing: the guest reads every byte of the initramfs at emulated
/// speed.
fn without_debuginfo(elf: &Path) -> Result<Vec<u8>> {
    let out = std::env::temp_dir().join(format!("advent-test-avx512-{}", std::process::id()));
    let stripped = Command::new("strip").arg("--strip-debug").arg("-o").arg(&out).arg(elf).status();
    let bytes = match stripped {
        Ok(s) if s.success() => std::fs::read(&out),
        _ => std::fs::read(elf),
    };
    let _ = std::fs::remove_file(&out);
    bytes.with_context(|| format!("reading {}", elf.display()))
}

/// The initramfs: busybox, the binaries (named by their targets) and their libraries, /init.
fn initramfs(binaries: &[PathBuf]) -> Result<(Vec<u8>, Vec<GuestRun>)> {
    let busybox = PathBuf::from("/bin/busybox");
    if !busybox.is_file() {
        bail!("test-avx512 needs /bin/busybox (Debian: apt-get install busybox-static)");
    }
    let mut cpio = Cpio::default();
    let mut dirs: Vec<String> = TOP_DIRS.iter().map(|d| d.to_string()).collect();
    for d in &dirs {
        cpio.dir(d)?;
    }
    let mut libs: Vec<PathBuf> = shared_libs(&busybox)?;
    for b in binaries {
        libs.extend(shared_libs(b)?);
    }
    libs.sort();
    libs.dedup();
    for lib in &libs {
        let mut at = PathBuf::new();
        for part in lib.parent().into_iter().flat_map(|p| p.components().skip(1)) {
            at.push(part);
            let name = at.to_string_lossy().into_owned();
            if !dirs.contains(&name) {
                cpio.dir(&name)?;
                dirs.push(name);
            }
        }
    }
    let read = |p: &Path| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
    for lib in &libs {
        cpio.file(lib.to_string_lossy().trim_start_matches('/'), 0o755, &read(lib)?)?;
    }
    cpio.file("bin/busybox", 0o755, &read(&busybox)?)?;
    let mut runs = Vec::new();
    for (b, path) in BINARIES.iter().zip(binaries) {
        let name = format!("{}-{}-{}", b.package, b.kind, b.target);
        cpio.file(&format!("t/{name}"), 0o755, &without_debuginfo(path)?)?;
        let args = if b.kind == "example" { vec![] } else { vec!["--test-threads=1".to_string()] };
        runs.push((name, args));
    }
    cpio.file("init", 0o755, init_script(&runs).as_bytes())?;
    Ok((cpio.finish(), runs))
}

/// Bochs' configuration: the CPU model, 1 GiB, the ISO as a CD, the serial port to a file,
/// no window (the VNC display with no wait for a client), no sound, guest time from the
/// instruction count.
fn bochsrc(opts: &Avx512Options, iso: &Path, serial: &Path, log: &Path) -> String {
    format!(
        "megs: 1024\n\
         cpu: model={cpu}, count=1, ips=200000000\n\
         romimage: file={BIOS}\n\
         vgaromimage: file={VGABIOS}\n\
         display_library: rfb, options=\"timeout=0\"\n\
         ata0-master: type=cdrom, path={iso}, status=inserted\n\
         boot: cdrom\n\
         com1: enabled=1, mode=file, dev={serial}\n\
         log: {log}\n\
         panic: action=fatal\nerror: action=report\ninfo: action=ignore\ndebug: action=ignore\n\
         sound: driver=dummy\nspeaker: enabled=0\n\
         clock: sync=none, time0=local\n",
        cpu = opts.cpu,
        iso = iso.display(),
        serial = serial.display(),
        log = log.display(),
    )
}

/// Writes `bytes` to `path`, naming it on failure.
fn write(path: &Path, bytes: &[u8]) -> Result<()> {
    std::fs::write(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// `cargo xtask test-avx512`.
pub fn test_avx512(opts: &Avx512Options) -> Result<()> {
    need_tool("bochs", "bochs")?;
    need_tool("xorriso", "xorriso")?;
    need_tool("ldd", "libc-bin")?;
    for (file, package) in HOST_FILES {
        if !Path::new(file).is_file() {
            bail!("test-avx512 needs {file} (Debian: apt-get install {package})");
        }
    }
    std::fs::create_dir_all(&opts.work).with_context(|| format!("creating {}", opts.work.display()))?;
    let work = opts.work.canonicalize().with_context(|| format!("resolving {}", opts.work.display()))?;
    let kernel = match &opts.kernel {
        Some(k) => k.clone(),
        None => debian_kernel(&work)?,
    };
    let binaries = build_binaries()?;
    let (archive, runs) = initramfs(&binaries)?;
    let tree = work.join("iso");
    let boot = tree.join("isolinux");
    if tree.exists() {
        std::fs::remove_dir_all(&tree).with_context(|| format!("removing {}", tree.display()))?;
    }
    std::fs::create_dir_all(&boot).with_context(|| format!("creating {}", boot.display()))?;
    write(&boot.join("initrd"), &archive)?;
    std::fs::copy(&kernel, boot.join("vmlinuz")).with_context(|| format!("copying {}", kernel.display()))?;
    for file in [ISOLINUX, LDLINUX] {
        let to = boot.join(Path::new(file).file_name().unwrap_or_default());
        std::fs::copy(file, &to).with_context(|| format!("copying {file} to {}", to.display()))?;
    }
    write(
        &boot.join("isolinux.cfg"),
        format!("SERIAL 0 115200\nDEFAULT t\nPROMPT 0\nTIMEOUT 1\nLABEL t\n  KERNEL vmlinuz\n  APPEND initrd=initrd {CMDLINE}\n")
            .as_bytes(),
    )?;
    let iso = work.join("boot.iso");
    run_command(
        Command::new("xorriso")
            .args(["-as", "mkisofs", "-quiet", "-o"])
            .arg(&iso)
            .args(["-b", "isolinux/isolinux.bin", "-c", "isolinux/boot.cat", "-no-emul-boot"])
            .args(["-boot-load-size", "4", "-boot-info-table"])
            .arg(&tree),
        "xorriso",
    )?;
    let (serial, log, rc) = (work.join("serial.txt"), work.join("bochs.log"), work.join("bochsrc"));
    for f in [&serial, &log] {
        let _ = std::fs::remove_file(f);
    }
    write(&rc, bochsrc(opts, &iso, &serial, &log).as_bytes())?;
    eprintln!(
        "test-avx512: booting {} on Bochs' {} ({} MiB initramfs); the guest's console is {}",
        kernel.display(),
        opts.cpu,
        archive.len() >> 20,
        serial.display()
    );
    let outcome = emulate(&rc, &serial, &log, Duration::from_secs(opts.timeout_s))?;
    judge(&outcome, &runs, &serial)
}

/// Runs Bochs on `rc` until the guest powers off, `/init` reports [`DONE`] or `limit`
/// passes, echoing the tests' lines of `serial` as they come.
fn emulate(rc: &Path, serial: &Path, log: &Path, limit: Duration) -> Result<Outcome> {
    // Debian's Bochs has its debugger built in, which stops before the first instruction:
    // "c" on its standard input continues, and the end of input quits it later.
    let mut bochs = Bochs(
        Command::new("bochs")
            .args(["-q", "-f"])
            .arg(rc)
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .context("could not start bochs")?,
    );
    if let Some(mut stdin) = bochs.0.stdin.take() {
        use std::io::Write;
        stdin.write_all(b"c\n").context("writing to bochs' standard input")?;
    }
    let start = Instant::now();
    let (mut console, mut seen, mut last_note) = (Console::default(), 0u64, Instant::now());
    let mut read_more = |console: &mut Console| -> Result<()> {
        let Ok(mut f) = std::fs::File::open(serial) else { return Ok(()) };
        let mut more = Vec::new();
        f.seek(SeekFrom::Start(seen))
            .and_then(|_| f.read_to_end(&mut more))
            .with_context(|| format!("reading {}", serial.display()))?;
        seen += more.len() as u64;
        for line in console.push(&more) {
            if echoed(&line) {
                eprintln!("  {line}");
            }
        }
        Ok(())
    };
    loop {
        std::thread::sleep(Duration::from_secs(2));
        read_more(&mut console)?;
        let outcome = read_outcome(&console.text);
        if outcome.done {
            return Ok(outcome);
        }
        if let Some(status) = bochs.0.try_wait().context("waiting for bochs")? {
            // What the guest wrote just before Bochs stopped, and a last line with no newline.
            read_more(&mut console)?;
            console.finish();
            let outcome = read_outcome(&console.text);
            if outcome.exits.is_empty() && outcome.running.is_none() {
                bail!("bochs stopped ({status}) before the tests ran; see {}", log.display());
            }
            return Ok(outcome);
        }
        if start.elapsed() > limit {
            let at = outcome.running.map(|r| format!(", in {r}")).unwrap_or_default();
            bail!("the emulation ran past {} s{at}; the guest's console is {}", limit.as_secs(), serial.display());
        }
        if last_note.elapsed() > Duration::from_secs(60) {
            eprintln!("test-avx512: {} min in emulation", start.elapsed().as_secs() / 60);
            last_note = Instant::now();
        }
    }
}

/// The Bochs process, killed when this is dropped (on every way out of [`emulate`]).
struct Bochs(std::process::Child);

impl Drop for Bochs {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The guest's console as whole lines: bytes come in arbitrary pieces, and a line is decoded
/// once it is complete, so that a character split between two reads stays whole.
#[derive(Default)]
pub struct Console {
    pending: Vec<u8>,
    /// Every complete line so far, each ending in `\n`, without carriage returns.
    pub text: String,
}

impl Console {
    /// Adds `bytes`, returning the lines they complete.
    pub fn push(&mut self, bytes: &[u8]) -> Vec<String> {
        self.pending.extend_from_slice(bytes);
        let mut lines = Vec::new();
        while let Some(i) = self.pending.iter().position(|&b| b == b'\n') {
            let raw: Vec<u8> = self.pending.drain(..=i).collect();
            lines.push(self.take(&raw));
        }
        lines
    }

    /// Ends the text with the last line, if it had no newline.
    pub fn finish(&mut self) {
        if !self.pending.is_empty() {
            let raw = std::mem::take(&mut self.pending);
            self.take(&raw);
        }
    }

    fn take(&mut self, raw: &[u8]) -> String {
        let line = String::from_utf8_lossy(raw).trim_end().to_string();
        self.text.push_str(&line);
        self.text.push('\n');
        line
    }
}

/// Whether a line of the guest's console is one of the tests' (echoed as progress).
fn echoed(line: &str) -> bool {
    line.starts_with("test ")
        || line.starts_with("ADVENT-")
        || line.starts_with("available")
        || line.starts_with("kernels run at")
        || line.contains("panicked")
}

/// Passes when the probe saw AVX-512 and every binary ran and exited 0.
fn judge(outcome: &Outcome, runs: &[GuestRun], serial: &Path) -> Result<()> {
    let available = outcome.available.as_deref().unwrap_or("");
    if !available.split_whitespace().any(|l| l == "avx512") {
        bail!(
            "the guest's kernels cannot run at avx512 (the probe said `available: {available}`); see {}",
            serial.display()
        );
    }
    let failed: Vec<String> = runs
        .iter()
        .filter_map(|(name, _)| match outcome.exits.iter().find(|(n, _)| n == name) {
            None => Some(format!("{name} did not finish")),
            Some((_, rc)) if *rc != 0 => Some(format!("{name} failed (exit {rc})")),
            Some(_) => None,
        })
        .collect();
    if !failed.is_empty() {
        bail!("in the guest: {}; see {}", failed.join(", "), serial.display());
    }
    eprintln!("test-avx512: every level test passed on the emulated AVX-512 CPU (levels: {available})");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One file's entry, byte for byte as the newc format lays it out (written out by hand).
    #[test]
    fn cpio_newc_by_hand() {
        let mut c = Cpio::default();
        c.file("ab", 0o644, b"xyz").unwrap();
        let data = c.finish();
        let mut want = b"070701".to_vec();
        for f in ["00000001", "000081A4", "00000000", "00000000", "00000001", "00000000", "00000003"] {
            want.extend_from_slice(f.as_bytes());
        }
        for f in ["00000000", "00000000", "00000000", "00000000", "00000003", "00000000"] {
            want.extend_from_slice(f.as_bytes());
        }
        // 110 header bytes + "ab\0" = 113, padded to 116; 3 data bytes padded to 4.
        want.extend_from_slice(b"ab\0\0\0\0");
        want.extend_from_slice(b"xyz\0");
        assert_eq!(&data[..want.len()], &want[..]);
        let trailer = &data[want.len()..];
        assert_eq!(&trailer[..6], b"070701");
        assert_eq!(&trailer[110..120], b"TRAILER!!!");
        assert_eq!(data.len() % 4, 0);
    }

    #[test]
    fn ldd_lines() {
        let text = "\tlinux-vdso.so.1 (0x00007ffd)\n\tlibc.so.6 => /lib/x86_64-linux-gnu/libc.so.6 (0x00007f)\n\
                    \t/lib64/ld-linux-x86-64.so.2 (0x00007f)\n";
        let libs = parse_ldd(text).unwrap();
        assert_eq!(
            libs,
            [PathBuf::from("/lib/x86_64-linux-gnu/libc.so.6"), PathBuf::from("/lib64/ld-linux-x86-64.so.2")]
        );
        assert!(parse_ldd("\tstatically linked\n").unwrap().is_empty());
        let loader = parse_ldd("\t/lib64/ld-linux-x86-64.so.2 => /usr/lib64/ld-linux-x86-64.so.2 (0x7f)\n").unwrap();
        assert_eq!(
            loader,
            [PathBuf::from("/lib64/ld-linux-x86-64.so.2"), PathBuf::from("/usr/lib64/ld-linux-x86-64.so.2")]
        );
        let missing = parse_ldd("\tlibfoo.so.1 => not found\n").unwrap_err();
        assert!(missing.to_string().contains("libfoo.so.1"));
    }

    /// Bytes in pieces become whole lines: a carriage return dropped, a character split
    /// between two reads kept whole, a last line without a newline kept by `finish`.
    #[test]
    fn console_lines() {
        let mut c = Console::default();
        assert!(c.push(b"ab").is_empty());
        assert_eq!(c.push(b"c\r\nd\xc3"), ["abc"]);
        assert_eq!(c.push(b"\xa9\n"), ["d\u{e9}"]);
        assert!(c.push(b"tail").is_empty());
        c.finish();
        assert_eq!(c.text, "abc\nd\u{e9}\ntail\n");
    }

    #[test]
    fn package_ids() {
        assert_eq!(package_name("path+file:///work/main/crates/advent-nn#0.1.0"), "advent-nn");
        assert_eq!(package_name("path+file:///work/main/crates/x#advent-simd@0.1.0"), "advent-simd");
        assert_eq!(package_name("registry+https://github.com/rust-lang/crates.io-index#pulp@0.22.2"), "pulp");
    }

    /// What `/init` prints, read back: a failure, a missing binary and a missing end.
    #[test]
    fn outcomes() {
        let runs = vec![("a".to_string(), vec![]), ("b".to_string(), vec!["--x".to_string()])];
        let script = init_script(&runs);
        assert!(script.contains("./b --x\necho \"ADVENT-END b $?\""));
        let serial = "boot\r\nADVENT-BEGIN a\r\navailable: portable avx2 avx512\r\nADVENT-END a 0\r\nADVENT-END b 101\r\nADVENT-DONE\r\n";
        let o = read_outcome(serial);
        assert_eq!(o.exits, [("a".to_string(), 0), ("b".to_string(), 101)]);
        assert_eq!(o.available.as_deref(), Some("portable avx2 avx512"));
        assert!(o.done);
        let err = judge(&o, &runs, Path::new("s")).unwrap_err().to_string();
        assert!(err.contains("b failed (exit 101)") && !err.contains("a "), "{err}");
        let partial = read_outcome("available: portable avx2 avx512\nADVENT-END a 0\nADVENT-BEGIN b\ntest x ... ok\n");
        assert!(!partial.done);
        assert_eq!(partial.running.as_deref(), Some("b"));
        assert!(judge(&partial, &runs, Path::new("s")).unwrap_err().to_string().contains("b did not finish"));
        let no512 = read_outcome("available: portable avx2\nADVENT-END a 0\nADVENT-END b 0\nADVENT-DONE\n");
        assert!(judge(&no512, &runs, Path::new("s")).unwrap_err().to_string().contains("cannot run at avx512"));
        let good = read_outcome("available: portable avx2 avx512\nADVENT-END a 0\nADVENT-END b 0\nADVENT-DONE\n");
        judge(&good, &runs, Path::new("s")).unwrap();
    }
}
