//! Process-wide settings that make CPU training with candle faster, for a binary to apply
//! first thing in `main` ([`tune`]), before any thread is spawned. A library never calls
//! them: they change the whole process (an environment variable, the C allocator's policy).
//! Measured on the two-core AVX-512 machine of `docs/BENCHMARKS.md`.

/// The three settings below; returns the thread count.
pub fn tune() -> usize {
    keep_freed_memory();
    short_candle_spin();
    pin_thread_count()
}

/// How many spin iterations candle's elementwise worker threads wait for the next op before
/// they sleep, set by [`short_candle_spin`]. candle's default is 25 000.
pub const CANDLE_SPIN_LIMIT: u32 = 100;

/// Sets `CANDLE_BARRIER_POOL_SPIN_LIMIT` to [`CANDLE_SPIN_LIMIT`] when it is unset.
///
/// Why: candle 0.11 runs its elementwise ops (the gradient additions of every backward, the
/// broadcasts) on a pool of its own beside rayon's (`candle_core::utils::BarrierPool`), whose
/// workers spin 25 000 times after each op before they park. Our convs, BatchNorm and loss
/// run on rayon between those ops, so on a two-core machine the spinning worker takes a core
/// from them: `perf` put it at 3% of a DeepLabv3+ training step's samples, gone with a limit
/// of 100 (docs/BENCHMARKS.md).
pub fn short_candle_spin() {
    if std::env::var_os("CANDLE_BARRIER_POOL_SPIN_LIMIT").is_none() {
        std::env::set_var("CANDLE_BARRIER_POOL_SPIN_LIMIT", CANDLE_SPIN_LIMIT.to_string());
    }
}

/// Sets `RAYON_NUM_THREADS` to candle's own CPU thread count when it is unset, and returns the
/// count.
///
/// Why: candle 0.11 asks for its thread count on every CPU matmul
/// (`candle_core::utils::get_num_threads`), and unless `RAYON_NUM_THREADS` is set that parses
/// `/proc/cpuinfo` each time (`num_cpus::get_physical`): about 7% of the InfoNCE attention of
/// the unfolding, which makes thousands of small matmuls a step. Side effect: rayon's pool
/// then has one thread per physical core (candle's count) rather than one per logical core.
pub fn pin_thread_count() -> usize {
    if let Some(n) = std::env::var("RAYON_NUM_THREADS").ok().and_then(|v| v.parse::<usize>().ok()).filter(|&n| n > 0) {
        return n;
    }
    let n = candle_core::utils::get_num_threads();
    std::env::set_var("RAYON_NUM_THREADS", n.to_string());
    n
}

/// With glibc: keeps freed memory in the process for reuse instead of handing it back to
/// the kernel after every tensor. Returns whether both settings took (always `false`
/// elsewhere, where it does nothing).
///
/// Why: glibc's mmap threshold moves with the sizes it sees freed, and the top of its heaps
/// is trimmed above twice that threshold, so a training step's large tensors (24 MB for the
/// logits of a batch of 8 at 128×256) keep going back to the kernel and coming back as fresh
/// pages: page faults, memory-cgroup charges and the kernel zeroing them. `perf` put that at
/// 42% of the unfolding's Bhattacharyya passes. Fixing the threshold at glibc's maximum
/// (32 MiB) and never trimming cut those passes' time by 22–30%. Peak RSS is what the step
/// needs at its peak either way; memory freed below the peak is kept for the next step.
pub fn keep_freed_memory() -> bool {
    imp::keep_freed_memory()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
mod imp {
    /// glibc's largest allowed mmap threshold on 64-bit (`HEAP_MAX_SIZE / 2`).
    const MMAP_THRESHOLD: libc::c_int = 32 << 20;

    #[allow(unsafe_code)]
    pub(super) fn keep_freed_memory() -> bool {
        // SAFETY: `mallopt` only sets glibc allocator parameters (it takes the arena lock
        // itself); it reads and writes no memory of ours, and any argument is accepted (an
        // invalid one makes it return 0).
        let (a, b) = unsafe {
            (
                libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD),
                libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX),
            )
        };
        a == 1 && b == 1
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
mod imp {
    pub(super) fn keep_freed_memory() -> bool {
        false
    }
}

#[cfg(test)]
mod tests {
    /// glibc accepts both settings (its documented range: the threshold at most 32 MiB on
    /// 64-bit), so the call is not silently a no-op on the machines that run CI.
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu", target_pointer_width = "64"))]
    fn glibc_takes_the_settings() {
        assert!(super::keep_freed_memory());
    }
}
