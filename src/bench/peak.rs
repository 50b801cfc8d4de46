//! The machine's fp32 arithmetic peak: fused multiply-adds on independent registers, with no
//! memory traffic, on every thread at once. No GEMM, whichever library, can run faster, so it
//! bounds every "share of ceiling" from above. The GEMM ceilings beside it (`gemm` crate on the
//! layer shapes) are what one library reaches; the gap between the two is what a better GEMM could
//! still win.

use std::time::Instant;

use serde::Serialize;

/// fp32 FMA throughput of all threads together.
#[derive(Debug, Clone, Serialize)]
pub struct FmaPeak {
    pub gflops: f64,
    /// The widest vector FMA this CPU runs: "avx512f", "avx2+fma", or "scalar" (no x86 FMA).
    pub instruction_set: &'static str,
    pub threads: usize,
}

/// Independent accumulators per thread: more than an FMA's latency times the FMA ports (5 x 2
/// on AMD Zen, 4 x 2 on Intel), so the units never wait on a result.
const ACCUMULATORS: usize = 12;

/// Best of `repeats` timed passes of `iterations` FMA rounds per thread, all threads of rayon's
/// pool at once.
pub fn fp32_fma_peak(iterations: u64, repeats: usize) -> FmaPeak {
    let threads = rayon::current_num_threads();
    let (instruction_set, lanes, kernel) = kernel();
    let flops_per_thread = iterations as f64 * (ACCUMULATORS * lanes * 2) as f64;
    kernel(iterations / 10); // warm-up: clocks up, pages in
    let mut best = f64::INFINITY;
    for _ in 0..repeats.max(1) {
        let began = Instant::now();
        let sums = rayon::broadcast(|_| kernel(iterations));
        best = best.min(began.elapsed().as_secs_f64());
        std::hint::black_box(sums);
    }
    FmaPeak {
        gflops: threads as f64 * flops_per_thread / best / 1e9,
        instruction_set,
        threads,
    }
}

type Kernel = fn(u64) -> f32;

fn kernel() -> (&'static str, usize, Kernel) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f") {
            return ("avx512f", 16, x86::avx512);
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return ("avx2+fma", 8, x86::avx2);
        }
    }
    ("scalar", 1, scalar)
}

fn scalar(iterations: u64) -> f32 {
    let mut acc = [0.0f32; ACCUMULATORS];
    let (a, b) = std::hint::black_box((0.999_999f32, 1e-7f32));
    for _ in 0..iterations {
        for x in &mut acc {
            *x = x.mul_add(a, b);
        }
    }
    acc.iter().sum()
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::ACCUMULATORS;

    /// `acc = acc * a + b` on every accumulator: a chain per register, none between them.
    macro_rules! fma_rounds {
        ($zero:expr, $set1:ident, $fmadd:ident, $add:ident, $iterations:expr) => {{
            let a = $set1(std::hint::black_box(0.999_999));
            let b = $set1(std::hint::black_box(1e-7));
            let mut acc = [$zero; ACCUMULATORS];
            for _ in 0..$iterations {
                // A fixed-size loop the compiler unrolls, the accumulators kept in registers.
                for x in acc.iter_mut() {
                    *x = $fmadd(*x, a, b);
                }
            }
            let mut total = acc[0];
            for x in &acc[1..] {
                total = $add(total, *x);
            }
            total
        }};
    }

    pub fn avx2(iterations: u64) -> f32 {
        #[target_feature(enable = "avx2,fma")]
        unsafe fn run(iterations: u64) -> f32 {
            let total: __m256 = fma_rounds!(
                _mm256_setzero_ps(),
                _mm256_set1_ps,
                _mm256_fmadd_ps,
                _mm256_add_ps,
                iterations
            );
            let mut lanes = [0.0f32; 8];
            _mm256_storeu_ps(lanes.as_mut_ptr(), total);
            lanes.iter().sum()
        }
        // SAFETY: `kernel` hands this out only where avx2 and fma were detected.
        unsafe { run(iterations) }
    }

    pub fn avx512(iterations: u64) -> f32 {
        #[target_feature(enable = "avx512f")]
        unsafe fn run(iterations: u64) -> f32 {
            let total: __m512 = fma_rounds!(
                _mm512_setzero_ps(),
                _mm512_set1_ps,
                _mm512_fmadd_ps,
                _mm512_add_ps,
                iterations
            );
            _mm512_reduce_add_ps(total)
        }
        // SAFETY: `kernel` hands this out only where avx512f was detected.
        unsafe { run(iterations) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The vector kernels do the arithmetic counted: each lane ends where the scalar chain does
    /// (a kernel the compiler had cut short would not). Speed itself is `hobble bench`'s, not a
    /// test's.
    #[test]
    fn every_kernel_runs_the_fmas_it_counts() {
        let (_, lanes, vector) = kernel();
        for iterations in [1, 7, 1000] {
            let lane = scalar(iterations) / ACCUMULATORS as f32;
            let per_lane = vector(iterations) / (ACCUMULATORS * lanes) as f32;
            assert!(lane > 0.0, "{lane}");
            assert!(
                (lane - per_lane).abs() <= 1e-5 * lane,
                "{iterations} rounds: {lane} vs {per_lane}"
            );
        }
        let peak = fp32_fma_peak(10_000, 1);
        assert!(peak.gflops.is_finite() && peak.gflops > 0.0, "{peak:?}");
        assert_eq!(peak.threads, rayon::current_num_threads());
    }
}
