//! This machine's FMA limit, measured: a register-only loop of independent FMAs, the ceiling
//! every kernel's GFLOP/s is reported against.

use std::time::Instant;

use crate::Kernel;

/// Independent accumulator chains: more than FMA latency × FMA ports on every x86 core (at
/// most 5 × 2), so the loop is bound by throughput, and few enough for AVX2's 16 registers.
pub(crate) const CHAINS: usize = 12;

/// Floating-point operations of one FMA-peak loop iteration on `kernel`.
fn flops_per_iter(kernel: Kernel) -> f64 {
    (CHAINS * kernel.lanes() * 2) as f64
}

/// GFLOP/s of `threads` threads each running `iters` iterations of the FMA loop at once.
///
/// # Panics
/// If the CPU does not run `kernel`.
pub fn fma_gflops(kernel: Kernel, threads: usize, iters: u64) -> f64 {
    assert!(kernel.is_available(), "peak: {kernel} not on this CPU");
    let run = move || match kernel {
        // SAFETY: the CPU runs the kernel (asserted above); the loop touches only registers.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx512 => unsafe { crate::simd::avx512::fma_loop(iters) },
        // SAFETY: as above.
        #[cfg(target_arch = "x86_64")]
        Kernel::Avx2Fma => unsafe { crate::simd::avx2::fma_loop(iters) },
        // SAFETY: the portable loop needs no CPU feature.
        _ => unsafe { crate::simd::portable::fma_loop(iters) },
    };
    let t = Instant::now();
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads.max(1)).map(|_| s.spawn(run)).collect();
        for h in handles {
            // a panicking loop is impossible (registers only); keep the value alive regardless
            std::hint::black_box(h.join().unwrap_or(0.0));
        }
    });
    let secs = t.elapsed().as_secs_f64().max(1e-9);
    threads.max(1) as f64 * iters as f64 * flops_per_iter(kernel) / secs / 1e9
}

/// The FMA loop, with the vector operations in scope (see `simd`).
macro_rules! peak_kernel {
    ($(#[$attr:meta])*) => {
        /// `iters` rounds of `CHAINS` independent FMAs; returns a value that depends on all of them.
        ///
        /// # Safety
        /// The CPU supports the module's features.
        $(#[$attr])*
        pub(crate) unsafe fn fma_loop(iters: u64) -> f32 {
            // SAFETY: register-only vector operations; the caller guarantees the features.
            unsafe {
                let mut acc = [splat(1.0); $crate::peak::CHAINS];
                let (a, b) = (splat(0.999_999), splat(1e-7));
                for _ in 0..iters {
                    for v in acc.iter_mut() {
                        *v = fma(*v, a, b);
                    }
                }
                let mut s = zero();
                for v in acc {
                    s = add(s, v);
                }
                let mut out = [0.0f32; W];
                store(out.as_mut_ptr(), s);
                out.iter().sum()
            }
        }
    };
}
pub(crate) use peak_kernel;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kernel_reports_a_positive_rate() {
        for k in Kernel::available() {
            let g = fma_gflops(k, 1, 1000);
            assert!(g.is_finite() && g > 0.0, "{k}: {g}");
        }
    }
}
