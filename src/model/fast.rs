//! The inference path used by planning: the trained ensemble's weights in plain row-major f32
//! arrays, multiplied with the `gemm` crate (AVX-512/AVX2 kernels) and a fused, vectorised
//! bias + swish pass.
//!
//! Why not burn: on this 2-core machine burn's whole-ensemble forward pass reached 31-47 GFLOP/s
//! against ~200 for `gemm` on the same shapes (its element-wise ops run on one thread and its
//! `silu` is slow); see BENCHMARKS.md. Training has its own hand-written path ([`super::backprop`]);
//! burn's network stays the reference and the checkpoint format, and this path is
//! tested to agree with burn's forward pass.
//!
//! Two exact rewrites make the pass cheaper: the input normalisation is folded into the first
//! layer (W' = W / std, b' = b - (mean / std) W), and the de-normalisation of the predicted mean
//! into the output layer's mean columns. Work is split into (member, block of rows) tasks that run
//! every layer back to back on one core, so a block's activations stay in cache.

use rayon::prelude::*;

use super::dynamics::{DynamicsModel, Prediction};
use super::ensemble::{tensor_values, EnsembleNet};
use super::error::ModelError;
use super::layout::StateLayout;
use super::normalizer::Normalizer;

/// Most rows of one member that one task pushes through the network: large blocks amortise
/// gemm's packing of the weights, which it repeats for every call.
pub const MAX_BLOCK_ROWS: usize = 400;

/// Rows per task for `rows` rows per member: at most `MAX_BLOCK_ROWS`, small enough that every
/// core gets about three tasks to balance the load, and equal within a member.
pub fn block_rows(rows: usize, members: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    let per_task = (rows * members)
        .div_ceil(threads * 3)
        .clamp(1, MAX_BLOCK_ROWS);
    let blocks = rows.div_ceil(per_task).max(1);
    rows.div_ceil(blocks).max(1)
}

/// One layer of [`PlainNet`]: [B][input][output] row-major weights, [B][output] biases.
#[derive(Debug, Clone, PartialEq)]
pub struct PlainLayer {
    pub input: usize,
    pub output: usize,
    pub weights: Vec<f32>,
    pub biases: Vec<f32>,
}

/// An ensemble network's weights as plain arrays, in normalised units (as trained).
#[derive(Debug, Clone, PartialEq)]
pub struct PlainNet {
    pub members: usize,
    pub layers: Vec<PlainLayer>,
    pub output_dim: usize,
    /// Learned log-variance bounds (max, min) of a probabilistic network.
    pub bounds: Option<(Vec<f32>, Vec<f32>)>,
}

impl PlainNet {
    /// The burn network's weights read back into plain arrays.
    pub fn of(net: &EnsembleNet) -> Self {
        let layers = net
            .weights
            .iter()
            .zip(&net.biases)
            .map(|(w, b)| {
                let (weights, dims) = tensor_values(&w.val());
                let (biases, _) = tensor_values(&b.val());
                PlainLayer {
                    input: dims[1],
                    output: dims[2],
                    weights,
                    biases,
                }
            })
            .collect();
        let bounds = match (&net.max_logvar, &net.min_logvar) {
            (Some(max), Some(min)) => {
                Some((tensor_values(&max.val()).0, tensor_values(&min.val()).0))
            }
            _ => None,
        };
        Self {
            members: net.members(),
            layers,
            output_dim: net.output_dim,
            bounds,
        }
    }

    /// These weights as a burn network on `device` (the inverse of [`PlainNet::of`]).
    pub fn to_net(&self, device: &burn::prelude::Device) -> EnsembleNet {
        use burn::module::Param;
        use burn::prelude::{Tensor, TensorData};
        let tensor = |values: &[f32], dims: [usize; 3]| {
            Param::from_tensor(Tensor::<3>::from_data(
                TensorData::new(values.to_vec(), dims),
                device,
            ))
        };
        let b = self.members;
        let d = self.output_dim;
        EnsembleNet {
            weights: self
                .layers
                .iter()
                .map(|l| tensor(&l.weights, [b, l.input, l.output]))
                .collect(),
            biases: self
                .layers
                .iter()
                .map(|l| tensor(&l.biases, [b, 1, l.output]))
                .collect(),
            max_logvar: self.bounds.as_ref().map(|(max, _)| tensor(max, [1, 1, d])),
            min_logvar: self.bounds.as_ref().map(|(_, min)| tensor(min, [1, 1, d])),
            output_dim: d,
        }
    }
}

/// Per-column constants of the log-variance repeated over `TILE_ROWS` rows, so that a run of
/// consecutive rows is processed as flat, equal-length slices.
#[derive(Debug, Clone)]
struct TiledBounds {
    max: Vec<f32>,
    min: Vec<f32>,
    /// 2 ln(target std): turns a normalised log-variance into real units.
    shift: Vec<f32>,
}

/// Rows per tile of [`TiledBounds`]: 8 rows of 26 = 208 floats = 13 AVX-512 vectors.
const TILE_ROWS: usize = 8;

#[derive(Debug, Clone)]
pub struct FastEnsemble {
    members: usize,
    layers: Vec<PlainLayer>,
    /// Width of the predicted mean (= state dimension).
    output_dim: usize,
    /// Bounds of the log-variance and the shift into real units, tiled; `None` for a
    /// deterministic model.
    tiled_bounds: Option<TiledBounds>,
    layout: StateLayout,
    kept: Vec<usize>,
    use_context: bool,
}

impl FastEnsemble {
    pub fn from_model(model: &DynamicsModel) -> Self {
        Self::from_plain(
            PlainNet::of(&model.net),
            &model.input_norm,
            &model.target_norm,
            &model.layout,
            model.config.use_damage,
        )
    }

    /// From weights in normalised units (as trained): folds the normalisers in.
    pub fn from_plain(
        net: PlainNet,
        input_norm: &Normalizer,
        target_norm: &Normalizer,
        layout: &StateLayout,
        use_context: bool,
    ) -> Self {
        let members = net.members;
        let mut layers = net.layers;
        // Fold input normalisation into the first layer.
        {
            let first = &mut layers[0];
            let (mean, std) = (&input_norm.mean, &input_norm.std);
            for m in 0..members {
                let w = &mut first.weights
                    [m * first.input * first.output..(m + 1) * first.input * first.output];
                let b = &mut first.biases[m * first.output..(m + 1) * first.output];
                for i in 0..first.input {
                    let row = &mut w[i * first.output..(i + 1) * first.output];
                    for (o, weight) in row.iter_mut().enumerate() {
                        *weight /= std[i];
                        b[o] -= mean[i] * *weight;
                    }
                }
            }
        }
        // Fold target de-normalisation into the mean columns of the output layer.
        let d = net.output_dim;
        {
            let last = layers.last_mut().expect("at least one layer");
            let (mean, std) = (&target_norm.mean, &target_norm.std);
            for m in 0..members {
                for i in 0..last.input {
                    let row = &mut last.weights[(m * last.input + i) * last.output
                        ..(m * last.input + i + 1) * last.output];
                    for o in 0..d {
                        row[o] *= std[o];
                    }
                }
                let b = &mut last.biases[m * last.output..(m + 1) * last.output];
                for o in 0..d {
                    b[o] = b[o] * std[o] + mean[o];
                }
            }
        }
        let tile =
            |v: &[f32]| -> Vec<f32> { (0..TILE_ROWS).flat_map(|_| v.iter().copied()).collect() };
        let shift: Vec<f32> = target_norm.std.iter().map(|s| 2.0 * s.ln()).collect();
        let tiled_bounds = net.bounds.map(|(max, min)| TiledBounds {
            max: tile(&max),
            min: tile(&min),
            shift: tile(&shift),
        });
        Self {
            members,
            layers,
            output_dim: d,
            tiled_bounds,
            kept: layout.kept_inputs(),
            layout: layout.clone(),
            use_context,
        }
    }

    pub fn members(&self) -> usize {
        self.members
    }

    pub fn input_dim(&self) -> usize {
        self.layers[0].input
    }

    pub fn output_dim(&self) -> usize {
        self.output_dim
    }

    pub fn probabilistic(&self) -> bool {
        self.tiled_bounds.is_some()
    }

    pub fn layout(&self) -> &StateLayout {
        &self.layout
    }

    pub fn uses_context(&self) -> bool {
        self.use_context
    }

    /// Floating-point operations of one row through one member.
    pub fn flops_per_row(&self) -> f64 {
        self.layers
            .iter()
            .map(|l| 2.0 * (l.input * l.output) as f64)
            .sum()
    }

    /// Raw (unnormalised) model inputs [B, rows, in] -> outputs [B, rows, D or 2D]: the mean change
    /// of the state in real units, then (probabilistic) its log-variance in real units.
    pub fn forward(
        &self,
        inputs: &[f32],
        rows: usize,
        outputs: &mut [f32],
    ) -> Result<(), ModelError> {
        let width_in = self.input_dim();
        let width_out = self.layers.last().expect("layers").output;
        if inputs.len() != self.members * rows * width_in {
            return Err(ModelError::Dimension {
                what: "inputs",
                got: inputs.len(),
                expected: self.members * rows * width_in,
            });
        }
        if outputs.len() != self.members * rows * width_out {
            return Err(ModelError::Dimension {
                what: "outputs",
                got: outputs.len(),
                expected: self.members * rows * width_out,
            });
        }
        // Tasks: (member, first row, row count), each owning its slice of the output.
        let mut tasks = Vec::new();
        let mut rest = outputs;
        let block = block_rows(rows, self.members);
        for member in 0..self.members {
            let mut start = 0;
            while start < rows {
                let count = block.min(rows - start);
                let (head, tail) = std::mem::take(&mut rest).split_at_mut(count * width_out);
                tasks.push((member, start, count, head));
                rest = tail;
                start += count;
            }
        }
        tasks
            .into_par_iter()
            .for_each(|(member, start, count, out)| {
                let offset = (member * rows + start) * width_in;
                self.forward_block(
                    member,
                    &inputs[offset..offset + count * width_in],
                    count,
                    out,
                );
            });
        Ok(())
    }

    fn forward_block(&self, member: usize, input: &[f32], rows: usize, out: &mut [f32]) {
        thread_local! {
            // Activations of one block, reused across calls: fresh buffers of this size would be
            // mapped and faulted in by the allocator on every call.
            static SCRATCH: std::cell::RefCell<(Vec<f32>, Vec<f32>)> = const { std::cell::RefCell::new((Vec::new(), Vec::new())) };
        }
        SCRATCH.with(|scratch| {
            let (a, b) = &mut *scratch.borrow_mut();
            self.forward_block_with(member, input, rows, out, a, b);
        });
    }

    fn forward_block_with(
        &self,
        member: usize,
        input: &[f32],
        rows: usize,
        out: &mut [f32],
        a: &mut Vec<f32>,
        b: &mut Vec<f32>,
    ) {
        let widest = self.layers.iter().map(|l| l.output).max().unwrap_or(0);
        a.resize(rows * widest, 0.0);
        b.resize(rows * widest, 0.0);
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            let w = &layer.weights
                [member * layer.input * layer.output..(member + 1) * layer.input * layer.output];
            let bias = &layer.biases[member * layer.output..(member + 1) * layer.output];
            let src: &[f32] = if l == 0 {
                input
            } else {
                &a[..rows * layer.input]
            };
            if l == last {
                matmul(rows, layer.output, layer.input, src, w, out);
                add_bias(out, bias);
            } else {
                matmul(
                    rows,
                    layer.output,
                    layer.input,
                    src,
                    w,
                    &mut b[..rows * layer.output],
                );
                bias_swish(&mut b[..rows * layer.output], bias);
                std::mem::swap(a, b);
            }
        }
        if let Some(tiled) = &self.tiled_bounds {
            // Gather the log-variance halves into one contiguous run so the bounds can be applied
            // in whole vector-width tiles, then scatter them back.
            let d = self.output_dim;
            a.clear();
            for row in out.chunks_exact(2 * d) {
                a.extend_from_slice(&row[d..]);
            }
            let tile = tiled.max.len();
            let mut tiles = a.chunks_exact_mut(tile);
            for chunk in &mut tiles {
                bound_logvar(chunk, &tiled.max, &tiled.min, &tiled.shift);
            }
            let rest = tiles.into_remainder();
            let n = rest.len();
            bound_logvar(rest, &tiled.max[..n], &tiled.min[..n], &tiled.shift[..n]);
            for (row, lv) in out.chunks_exact_mut(2 * d).zip(a.chunks_exact(d)) {
                row[d..].copy_from_slice(lv);
            }
        }
    }

    /// Builds raw inputs for [B, rows] (state, context, action) triples, on all cores.
    pub fn write_inputs(
        &self,
        states: &[f32],
        contexts: &[f32],
        actions: &[f32],
        total_rows: usize,
        inputs: &mut [f32],
    ) {
        const CHUNK_ROWS: usize = 512;
        let l = &self.layout;
        let width = self.input_dim();
        inputs[..total_rows * width]
            .par_chunks_mut(CHUNK_ROWS * width)
            .enumerate()
            .for_each(|(chunk, out)| {
                l.write_input_rows(
                    &self.kept,
                    self.use_context,
                    states,
                    contexts,
                    actions,
                    chunk * CHUNK_ROWS,
                    out,
                );
            });
    }

    /// Same contract as [`DynamicsModel::predict`], on the fast path.
    pub fn predict(
        &self,
        states: &[f32],
        contexts: &[f32],
        actions: &[f32],
        rows: usize,
    ) -> Result<Prediction, ModelError> {
        let total = self.members * rows;
        let l = &self.layout;
        l.check_rows(states, contexts, actions, total, self.use_context)?;
        let mut inputs = vec![0.0; total * self.input_dim()];
        self.write_inputs(states, contexts, actions, total, &mut inputs);
        if let Some(index) = inputs.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::NotFinite {
                what: "model input",
                index,
            });
        }
        let width_out = self.layers.last().expect("layers").output;
        let mut outputs = vec![0.0; total * width_out];
        self.forward(&inputs, rows, &mut outputs)?;
        let d = self.output_dim;
        let mut mean_next = states.to_vec();
        for (next, out) in mean_next
            .chunks_exact_mut(d)
            .zip(outputs.chunks_exact(width_out))
        {
            next.iter_mut()
                .zip(&out[..d])
                .for_each(|(s, delta)| *s += delta);
            l.renormalise(next);
        }
        let variance = self.probabilistic().then(|| {
            outputs
                .chunks_exact(width_out)
                .flat_map(|o| o[d..].iter().map(|lv| lv.exp()))
                .collect()
        });
        Ok(Prediction {
            mean_next,
            variance,
        })
    }
}

/// C[m x n] = A[m x k] * B[k x n], all row-major and contiguous, on the calling thread.
pub fn matmul(m: usize, n: usize, k: usize, a: &[f32], b: &[f32], c: &mut [f32]) {
    matmul_with(m, n, k, a, b, c, gemm::Parallelism::None);
}

/// As [`matmul`], with gemm's own threading.
pub fn matmul_with(
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    c: &mut [f32],
    parallelism: gemm::Parallelism,
) {
    gemm_strided((m, n, k), c, false, a, (k, 1), b, (n, 1), parallelism);
}

/// c (m x n) = [c +] a (m x k) b (k x n), the operands given by row and column strides, so that
/// transposes are read in place. Every product in hobble goes through here.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm_strided(
    (m, n, k): (usize, usize, usize),
    c: &mut [f32],
    accumulate: bool,
    a: &[f32],
    (a_rs, a_cs): (usize, usize),
    b: &[f32],
    (b_rs, b_cs): (usize, usize),
    parallelism: gemm::Parallelism,
) {
    if m == 0 || n == 0 || k == 0 {
        return;
    }
    assert!(
        c.len() >= m * n
            && a.len() > (m - 1) * a_rs + (k - 1) * a_cs
            && b.len() > (k - 1) * b_rs + (n - 1) * b_cs,
        "gemm operand sizes"
    );
    // SAFETY: the assert keeps every element the strides address inside its slice; `c` is
    // exclusively borrowed and does not alias `a` or `b`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            a.as_ptr(),
            a_cs as isize,
            a_rs as isize,
            b.as_ptr(),
            b_cs as isize,
            b_rs as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            parallelism,
        );
    }
}

fn add_bias(rows: &mut [f32], bias: &[f32]) {
    for row in rows.chunks_exact_mut(bias.len()) {
        row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
    }
}

/// e^x to within a few f32 ulps, written so that the compiler vectorises it: 2^n by exponent
/// bits, e^f on [-ln2/2, ln2/2] by its degree-6 Taylor polynomial (truncation error < 2e-7).
#[inline(always)]
pub fn fast_exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const ROUND: f32 = 12_582_912.0; // 1.5 * 2^23: adding and subtracting rounds to an integer
                                     // Cody-Waite reduction: ln 2 split in a part exact in f32 and a remainder, so that f is
                                     // accurate even where n is large.
    const LN2_HI: f32 = 0.693_145_75;
    const LN2_LO: f32 = 1.428_606_8e-6;
    let x = x.clamp(-87.0, 88.0);
    let shifted = x * LOG2E + ROUND;
    let n = shifted - ROUND;
    // n as an integer, read from the mantissa bits (a float-to-int cast would not vectorise).
    let n_int = shifted.to_bits().wrapping_sub(ROUND.to_bits()) as i32;
    let f = (x - n * LN2_HI) - n * LN2_LO;
    let p = 1.0
        + f * (1.0
            + f * (0.5
                + f * (1.0 / 6.0 + f * (1.0 / 24.0 + f * (1.0 / 120.0 + f * (1.0 / 720.0))))));
    f32::from_bits((n_int.wrapping_add(127) as u32) << 23) * p
}

/// ln(m) for m in [1, 2], as 2 atanh(t) with t = (m - 1) / (m + 1) <= 1/3 (series to t^11:
/// error < 1e-7).
#[inline(always)]
fn ln_1_to_2(m: f32) -> f32 {
    let t = (m - 1.0) / (m + 1.0);
    let t2 = t * t;
    2.0 * t
        * (1.0
            + t2 * (1.0 / 3.0
                + t2 * (1.0 / 5.0 + t2 * (1.0 / 7.0 + t2 * (1.0 / 9.0 + t2 * (1.0 / 11.0))))))
}

/// softplus(x) = ln(1 + e^x) = max(x, 0) + ln(1 + e^-|x|), vectorisable.
#[inline(always)]
pub(crate) fn fast_softplus(x: f32) -> f32 {
    x.max(0.0) + ln_1_to_2(1.0 + fast_exp(-x.abs()))
}

/// PETS's soft bounds on a row of raw log-variances, then the shift into real units.
#[inline(always)]
fn bound_logvar_portable(row: &mut [f32], max: &[f32], min: &[f32], shift: &[f32]) {
    for (((v, hi), lo), sh) in row.iter_mut().zip(max).zip(min).zip(shift) {
        let upper = hi - fast_softplus(hi - *v);
        *v = lo + fast_softplus(upper - lo) + sh;
    }
}

#[inline(always)]
fn bias_swish_portable(rows: &mut [f32], bias: &[f32]) {
    // Two flat passes vectorise better than one pass with a per-row bias index.
    for row in rows.chunks_exact_mut(bias.len()) {
        row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
    }
    for v in rows.iter_mut() {
        *v = *v / (1.0 + fast_exp(-*v));
    }
}

/// Defines `$name` to run `$portable` compiled for the widest vector unit this CPU has (AVX-512,
/// else AVX2 + FMA, else the baseline), chosen at run time.
macro_rules! with_widest_simd {
    ($(#[$doc:meta])* pub fn $name:ident($($arg:ident: $ty:ty),*) => $portable:ident) => {
        $(#[$doc])*
        pub fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) { $portable($($arg),*) }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn avx2($($arg: $ty),*) { $portable($($arg),*) }
                if std::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU supports AVX-512F (checked just above).
                    return unsafe { avx512($($arg),*) };
                }
                if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports AVX2 and FMA (checked just above).
                    return unsafe { avx2($($arg),*) };
                }
            }
            $portable($($arg),*)
        }
    };
}
pub(crate) use with_widest_simd;

with_widest_simd! {
    /// [`bias_swish`] without the AVX-512 intrinsics (AVX2 or baseline).
    pub fn bias_swish_generic(rows: &mut [f32], bias: &[f32]) => bias_swish_portable
}

/// rows[i][j] = swish(rows[i][j] + bias[j]).
pub fn bias_swish(rows: &mut [f32], bias: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx512f") {
        // SAFETY: the CPU supports AVX-512F (checked just above).
        return unsafe { avx512::bias_swish(rows, bias) };
    }
    bias_swish_generic(rows, bias)
}

/// Swish with AVX-512 intrinsics: the same exp as [`fast_exp`], and the division replaced by a
/// 14-bit reciprocal estimate refined by one Newton step (relative error ~1e-8), which halves
/// the cost of the pass on this machine (the division alone took half of it).
#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx512f")]
    pub unsafe fn bias_swish(rows: &mut [f32], bias: &[f32]) {
        for row in rows.chunks_exact_mut(bias.len()) {
            row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
        }
        let mut chunks = rows.chunks_exact_mut(16);
        for chunk in &mut chunks {
            // SAFETY: `chunk` holds exactly 16 f32, the width of one unaligned load and store.
            unsafe {
                let x = _mm512_loadu_ps(chunk.as_ptr());
                let e = exp(_mm512_sub_ps(_mm512_setzero_ps(), x));
                let d = _mm512_add_ps(_mm512_set1_ps(1.0), e);
                let r = _mm512_rcp14_ps(d);
                let r = _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.0)));
                _mm512_storeu_ps(chunk.as_mut_ptr(), _mm512_mul_ps(x, r));
            }
        }
        for v in chunks.into_remainder() {
            *v /= 1.0 + super::fast_exp(-*v);
        }
    }

    #[target_feature(enable = "avx512f")]
    unsafe fn exp(x: __m512) -> __m512 {
        const ROUND: f32 = 12_582_912.0;
        let x = _mm512_min_ps(
            _mm512_max_ps(x, _mm512_set1_ps(-87.0)),
            _mm512_set1_ps(88.0),
        );
        let shifted = _mm512_fmadd_ps(
            x,
            _mm512_set1_ps(std::f32::consts::LOG2_E),
            _mm512_set1_ps(ROUND),
        );
        let n = _mm512_sub_ps(shifted, _mm512_set1_ps(ROUND));
        let n_int = _mm512_sub_epi32(
            _mm512_castps_si512(shifted),
            _mm512_set1_epi32(ROUND.to_bits() as i32),
        );
        let f = _mm512_fnmadd_ps(n, _mm512_set1_ps(0.693_145_75), x);
        let f = _mm512_fnmadd_ps(n, _mm512_set1_ps(1.428_606_8e-6), f);
        let mut p = _mm512_set1_ps(1.0 / 720.0);
        for c in [1.0 / 120.0, 1.0 / 24.0, 1.0 / 6.0, 0.5, 1.0, 1.0] {
            p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(c));
        }
        let scale = _mm512_castsi512_ps(_mm512_slli_epi32::<23>(_mm512_add_epi32(
            n_int,
            _mm512_set1_epi32(127),
        )));
        _mm512_mul_ps(p, scale)
    }
}

with_widest_simd! {
    /// Soft-bounds a row of raw log-variances and shifts them into real units.
    pub fn bound_logvar(row: &mut [f32], max: &[f32], min: &[f32], shift: &[f32]) => bound_logvar_portable
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fast_exp_and_swish_match_the_library_functions() {
        let mut worst = 0.0f32;
        for i in -2000..=2000 {
            let x = i as f32 * 0.043;
            let rel = (fast_exp(x) - x.exp()).abs() / x.exp();
            worst = worst.max(rel);
        }
        assert!(worst < 1e-6, "fast_exp relative error {worst}");
        let mut rows: Vec<f32> = (0..64).map(|i| (i as f32 - 32.0) * 0.7).collect();
        let bias = vec![0.25; 8];
        let expected: Vec<f32> = rows
            .iter()
            .map(|v| {
                let x = v + 0.25;
                x / (1.0 + (-x).exp())
            })
            .collect();
        bias_swish(&mut rows, &bias);
        for (got, want) in rows.iter().zip(&expected) {
            assert!(
                (got - want).abs() <= 1e-5 * want.abs().max(1.0),
                "{got} vs {want}"
            );
        }
    }

    #[test]
    fn fast_softplus_matches_the_exact_one() {
        for i in -400..=400 {
            let x = i as f32 * 0.1;
            let exact = (x as f64).exp().ln_1p() as f32;
            let got = fast_softplus(x);
            assert!(
                (got - exact).abs() <= 2e-6 * exact.abs().max(1.0),
                "softplus({x}) = {got}, exact {exact}"
            );
        }
    }

    #[test]
    fn matmul_matches_the_naive_product() {
        let (m, n, k) = (7, 5, 3);
        let a: Vec<f32> = (0..m * k).map(|i| i as f32 * 0.1).collect();
        let b: Vec<f32> = (0..k * n).map(|i| 1.0 - i as f32 * 0.05).collect();
        let mut c = vec![0.0; m * n];
        matmul(m, n, k, &a, &b, &mut c);
        for i in 0..m {
            for j in 0..n {
                let want: f32 = (0..k).map(|p| a[i * k + p] * b[p * n + j]).sum();
                assert!((c[i * n + j] - want).abs() < 1e-5);
            }
        }
    }
}
