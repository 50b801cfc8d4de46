//! The training path: the M-step loss of [`super::train`] (Eq. 1 and 2: Gaussian NLL of each
//! recorded next state along the model's own M-step rollout), its gradients written out by hand
//! over `gemm`, and Adam, on the plain-array weights of [`PlainNet`].
//!
//! Why not burn's autodiff: on the 2-core reference machine a burn training step at the paper's
//! shape ran at 19-20 steps/s (M = 1), against mbrl-lib's 147-161 on the same CPU. Burn's element
//! work runs on one thread, every op allocates a tensor, and the autodiff graph is rebuilt per
//! step. Here each (member, block of rows) is one task that runs its whole rollout forward and
//! back on one core, with fused bias + swish + derivative and single-threaded GEMMs whose
//! operands stay in cache; the tasks' gradients are summed at the end. Burn's autodiff stays the
//! reference: the tests compare gradients and whole loss curves against it.
//!
//! The objective, with k = 1 / (rows per member x D x M), for every member b and step i:
//! `k sum (target - mean)^2 e^-lv + lv` (the deterministic model: `k sum (target - mean)^2`),
//! where `target = (s_{i+1} - p_i - mu_t) / sigma_t` and `p_{i+1} = renorm(p_i + mean sigma_t +
//! mu_t)` (the quaternion divided by its norm + 1e-8, as in the burn loss). Gradients flow into
//! `p_i` through the target, the next input and the next predicted state.

use rayon::prelude::*;

use super::fast::{fast_exp, fast_softplus, gemm_strided, PlainLayer, PlainNet};
use super::layout::StateLayout;
use super::normalizer::Normalizer;

/// Everything of the loss that is not a weight: normalisers and where the state feeds the input.
#[derive(Debug, Clone)]
pub struct LossConstants {
    layout: StateLayout,
    kept: Vec<usize>,
    use_context: bool,
    input_mean: Vec<f32>,
    input_std: Vec<f32>,
    target_mean: Vec<f32>,
    target_std: Vec<f32>,
}

impl LossConstants {
    pub fn new(
        layout: &StateLayout,
        use_context: bool,
        input_norm: &Normalizer,
        target_norm: &Normalizer,
    ) -> Self {
        Self {
            layout: layout.clone(),
            kept: layout.kept_inputs(),
            use_context,
            input_mean: input_norm.mean.clone(),
            input_std: input_norm.std.clone(),
            target_mean: target_norm.mean.clone(),
            target_std: target_norm.std.clone(),
        }
    }
}

/// One batch of M-step windows in plain arrays, `rows` windows per member: states
/// [B][M + 1][rows][S], actions [B][M][rows][A], contexts [B][rows][C] (empty without context).
#[derive(Debug, Clone, Default)]
pub struct PlainBatch {
    pub members: usize,
    pub rows: usize,
    pub steps: usize,
    pub states: Vec<f32>,
    pub actions: Vec<f32>,
    pub contexts: Vec<f32>,
}

impl PlainBatch {
    /// `rows` consecutive rows' states at one step, [rows][S].
    fn states_of(&self, s: usize, member: usize, step: usize, first: usize, rows: usize) -> &[f32] {
        let at = ((member * (self.steps + 1) + step) * self.rows + first) * s;
        &self.states[at..at + rows * s]
    }

    fn action(&self, a: usize, member: usize, step: usize, row: usize) -> &[f32] {
        let at = ((member * self.steps + step) * self.rows + row) * a;
        &self.actions[at..at + a]
    }

    fn context(&self, c: usize, member: usize, row: usize) -> &[f32] {
        let at = (member * self.rows + row) * c;
        &self.contexts[at..at + c]
    }
}

/// A network of zeros shaped like `net`: the container for its gradients and Adam moments.
pub fn zeros_like(net: &PlainNet) -> PlainNet {
    PlainNet {
        members: net.members,
        layers: net
            .layers
            .iter()
            .map(|l| PlainLayer {
                input: l.input,
                output: l.output,
                weights: vec![0.0; l.weights.len()],
                biases: vec![0.0; l.biases.len()],
            })
            .collect(),
        output_dim: net.output_dim,
        bounds: net
            .bounds
            .as_ref()
            .map(|(max, min)| (vec![0.0; max.len()], vec![0.0; min.len()])),
    }
}

/// Every parameter array of a network, in a fixed order (for Adam).
fn arrays_mut(net: &mut PlainNet) -> Vec<&mut [f32]> {
    let mut out: Vec<&mut [f32]> = Vec::new();
    for layer in net.layers.iter_mut() {
        out.push(&mut layer.weights);
        out.push(&mut layer.biases);
    }
    if let Some((max, min)) = net.bounds.as_mut() {
        out.push(max);
        out.push(min);
    }
    out
}

fn arrays(net: &PlainNet) -> Vec<&[f32]> {
    let mut out: Vec<&[f32]> = Vec::new();
    for layer in &net.layers {
        out.push(&layer.weights);
        out.push(&layer.biases);
    }
    if let Some((max, min)) = net.bounds.as_ref() {
        out.push(max);
        out.push(min);
    }
    out
}

/// Row blocks per member: the fewest for which the (member, block) tasks split evenly into one
/// run per thread (5 members on 2 threads: 2 blocks, 5 tasks a thread). More blocks would only
/// make the GEMMs smaller: a thread's run shares one gradient accumulator.
fn blocks_per_member(rows: usize, members: usize) -> usize {
    let threads = rayon::current_num_threads().max(1);
    let (mut a, mut b) = (members.max(1), threads);
    while b > 0 {
        (a, b) = (b, a % b);
    }
    (threads / a).clamp(1, rows.max(1))
}

/// The M-step objective of `batch` under `net` (summed over members, as burn's loss) and its
/// gradient with respect to every weight, bias and log-variance bound. Weight decay and the
/// bound penalty are not included (see [`add_regularisers`]).
pub fn loss_and_gradients(
    net: &PlainNet,
    constants: &LossConstants,
    batch: &PlainBatch,
) -> (f64, PlainNet) {
    assert_eq!(batch.members, net.members, "batch and network members");
    assert!(batch.steps >= 1 && batch.rows >= 1, "an empty batch");
    let blocks = blocks_per_member(batch.rows, batch.members);
    let per_block = batch.rows.div_ceil(blocks);
    let tasks: Vec<(usize, usize, usize)> = (0..batch.members)
        .flat_map(|member| {
            (0..batch.rows)
                .step_by(per_block)
                .map(move |first| (member, first, per_block.min(batch.rows - first)))
        })
        .collect();
    // One run of consecutive tasks per thread, each with one gradient accumulator (not one per
    // task: fewer buffers to zero and sum), summed in order: a step's result depends on the task
    // and thread counts, not on which thread took which run, so training repeats exactly for a
    // seed and a thread count.
    let threads = rayon::current_num_threads().max(1);
    let runs: Vec<(f64, PlainNet)> = tasks
        .par_chunks(tasks.len().div_ceil(threads))
        .map(|run| {
            let mut grads = zeros_like(net);
            let loss = run
                .iter()
                .map(|&task| block_gradients(net, constants, batch, task, &mut grads))
                .sum();
            (loss, grads)
        })
        .collect();
    let mut runs = runs.into_iter();
    let (mut loss, mut grads) = runs.next().expect("at least one task");
    for (run_loss, run_grads) in runs {
        loss += run_loss;
        for (into, from) in arrays_mut(&mut grads).into_iter().zip(arrays(&run_grads)) {
            add_into(into, from);
        }
    }
    (loss, grads)
}

/// Adds the gradients of PETS's regularisers: per-layer weight decay `decay_l ||W_l||^2 / 2` and
/// `penalty (sum max_logvar - sum min_logvar)`.
pub fn add_regularisers(net: &PlainNet, grads: &mut PlainNet, decay: &[f64], penalty: f64) {
    for ((g, w), &lambda) in grads.layers.iter_mut().zip(&net.layers).zip(decay) {
        if lambda > 0.0 {
            let lambda = lambda as f32;
            g.weights
                .iter_mut()
                .zip(&w.weights)
                .for_each(|(g, w)| *g += lambda * w);
        }
    }
    if let Some((max, min)) = grads.bounds.as_mut() {
        let penalty = penalty as f32;
        max.iter_mut().for_each(|g| *g += penalty);
        min.iter_mut().for_each(|g| *g -= penalty);
    }
}

/// Adds the gradient of an L2 pull towards `start`, `anchor ||theta - theta_start||^2 / 2` over
/// every parameter (L2-SP, Li et al. 2018): a fine-tune may fit new data only as far as it pays
/// for leaving the weights it started from.
pub fn add_anchor(net: &PlainNet, grads: &mut PlainNet, start: &PlainNet, anchor: f32) {
    for ((g, w), w0) in arrays_mut(grads)
        .into_iter()
        .zip(arrays(net))
        .zip(arrays(start))
    {
        for ((g, w), w0) in g.iter_mut().zip(w).zip(w0) {
            *g += anchor * (w - w0);
        }
    }
}

/// Zeroes every gradient where `mask` is 0, so that Adam leaves those parameters exactly as they
/// are (its moments stay 0 and so does its step).
pub fn mask_gradients(grads: &mut PlainNet, mask: &PlainNet) {
    for (g, m) in arrays_mut(grads).into_iter().zip(arrays(mask)) {
        g.iter_mut().zip(m).for_each(|(g, m)| *g *= m);
    }
}

/// A mask of `net`'s shape that is 1 only on the first layer's weights from inputs
/// `rows` (every member, every output), 0 on every other weight, bias and bound.
pub fn first_layer_rows_mask(net: &PlainNet, rows: std::ops::Range<usize>) -> PlainNet {
    let mut mask = zeros_like(net);
    if let Some(first) = mask.layers.first_mut() {
        let (input, output) = (first.input, first.output);
        for member in 0..net.members {
            for row in rows.clone() {
                let at = (member * input + row) * output;
                first.weights[at..at + output].fill(1.0);
            }
        }
    }
    mask
}

fn add_into(into: &mut [f32], from: &[f32]) {
    into.iter_mut().zip(from).for_each(|(a, b)| *a += b);
}

thread_local! {
    /// Buffers of finished blocks, reused by the next block on this thread: fresh buffers would
    /// be zeroed (or mapped and faulted in) on every step, which cost ~5% of a step.
    static SCRATCH: std::cell::RefCell<Vec<Vec<f32>>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// A buffer of `len` floats from this thread's pool. Its contents are stale: every user
/// overwrites it whole before reading it.
fn scratch(len: usize) -> Vec<f32> {
    let mut buffer = SCRATCH
        .with(|pool| pool.borrow_mut().pop())
        .unwrap_or_default();
    if buffer.len() >= len {
        buffer.truncate(len);
    } else {
        buffer.resize(len, 0.0);
    }
    buffer
}

/// Gives buffers back to this thread's pool.
fn recycle(buffers: impl IntoIterator<Item = Vec<f32>>) {
    SCRATCH.with(|pool| pool.borrow_mut().extend(buffers));
}

/// What the forward pass of one step keeps for the backward pass.
struct StepCache {
    /// Normalised inputs [rows][in].
    input: Vec<f32>,
    /// Hidden activations swish(z) and their derivatives swish'(z), per hidden layer [rows][H].
    hidden: Vec<Vec<f32>>,
    hidden_slope: Vec<Vec<f32>>,
    /// target - mean [rows][D].
    residual: Vec<f32>,
    /// e^-lv [rows][D] (probabilistic).
    precision: Vec<f32>,
    /// softplus' of the two soft bounds [rows][D] (probabilistic).
    upper_slope: Vec<f32>,
    lower_slope: Vec<f32>,
    /// The quaternion before renormalisation [rows][4] (if the layout has one).
    quaternion: Vec<f32>,
}

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

/// z += bias; then hidden = swish(z) and slope = swish'(z) = s (1 + z (1 - s)), s = sigmoid(z).
#[inline(always)]
fn bias_swish_slope_portable(z: &mut [f32], bias: &[f32], slope: &mut [f32]) {
    for row in z.chunks_exact_mut(bias.len()) {
        row.iter_mut().zip(bias).for_each(|(v, b)| *v += b);
    }
    for (v, d) in z.iter_mut().zip(slope.iter_mut()) {
        let s = sigmoid(*v);
        *d = s * (1.0 + *v * (1.0 - s));
        *v *= s;
    }
}

#[inline(always)]
fn scale_by_portable(values: &mut [f32], by: &[f32]) {
    values.iter_mut().zip(by).for_each(|(v, s)| *v *= s);
}

super::fast::with_widest_simd! {
    /// [`bias_swish_slope_portable`] for the widest vector unit.
    pub fn bias_swish_slope(z: &mut [f32], bias: &[f32], slope: &mut [f32]) => bias_swish_slope_portable
}

super::fast::with_widest_simd! {
    /// values[i] *= by[i], for the widest vector unit.
    pub fn scale_by(values: &mut [f32], by: &[f32]) => scale_by_portable
}

/// Sum of a slice, vectorised: eight running sums (a plain float sum does not vectorise).
fn sum(values: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let mut chunks = values.chunks_exact(8);
    for chunk in &mut chunks {
        lanes.iter_mut().zip(chunk).for_each(|(l, v)| *l += v);
    }
    lanes.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>()
}

/// One row of the Gaussian fit term: target = (next - p - mu_t) / sigma_t, the soft-bounded
/// log-variance, `(target - mean)^2 e^-lv + lv` into `terms`, what the backward pass needs; then
/// p becomes p + mean sigma_t + mu_t (renormalised by the caller).
#[inline(always)]
fn gaussian_fit_row_portable(
    (mean, raw): (&[f32], &[f32]),
    next: &[f32],
    predicted: &mut [f32],
    (target_mean, target_std): (&[f32], &[f32]),
    (max, min): (&[f32], &[f32]),
    (residual, precision, upper_slope, lower_slope): (
        &mut [f32],
        &mut [f32],
        &mut [f32],
        &mut [f32],
    ),
    terms: &mut [f32],
) {
    let d = mean.len();
    for j in 0..d {
        let target = (next[j] - predicted[j] - target_mean[j]) / target_std[j];
        let diff = target - mean[j];
        let to_upper = max[j] - raw[j];
        let upper = max[j] - fast_softplus(to_upper);
        let to_lower = upper - min[j];
        let lv = min[j] + fast_softplus(to_lower);
        let inv = fast_exp(-lv);
        residual[j] = diff;
        precision[j] = inv;
        upper_slope[j] = sigmoid(to_upper);
        lower_slope[j] = sigmoid(to_lower);
        terms[j] = diff * diff * inv + lv;
        predicted[j] += mean[j] * target_std[j] + target_mean[j];
    }
}

/// [`gaussian_fit_row_portable`] for the deterministic model: `(target - mean)^2`.
#[inline(always)]
fn squared_fit_row_portable(
    mean: &[f32],
    next: &[f32],
    predicted: &mut [f32],
    (target_mean, target_std): (&[f32], &[f32]),
    residual: &mut [f32],
    terms: &mut [f32],
) {
    for j in 0..mean.len() {
        let target = (next[j] - predicted[j] - target_mean[j]) / target_std[j];
        let diff = target - mean[j];
        residual[j] = diff;
        terms[j] = diff * diff;
        predicted[j] += mean[j] * target_std[j] + target_mean[j];
    }
}

/// One row of the fit term's backward pass. On entry `grad` is dL/du (u = p + mean sigma_t +
/// mu_t); on exit dL/dp. Writes dL/dmean and dL/draw log-variance, and adds the bounds' gradients.
#[inline(always)]
fn fit_row_backward_portable(
    grad: &mut [f32],
    residual: &[f32],
    bounds: Option<(&[f32], &[f32], &[f32])>,
    target_std: &[f32],
    coeff: f32,
    (mean_grad, raw_grad): (&mut [f32], &mut [f32]),
    (max_grad, min_grad): (&mut [f32], &mut [f32]),
) {
    let d = residual.len();
    match bounds {
        Some((precision, upper_slope, lower_slope)) => {
            for j in 0..d {
                let (diff, inv) = (residual[j], precision[j]);
                let fit = -2.0 * coeff * diff * inv;
                let lv = coeff * (1.0 - diff * diff * inv);
                // Through the next state and the fit term; the target holds -p / sigma_t.
                mean_grad[j] = grad[j] * target_std[j] + fit;
                grad[j] += fit / target_std[j];
                let upper = lv * lower_slope[j];
                min_grad[j] += lv * (1.0 - lower_slope[j]);
                max_grad[j] += upper * (1.0 - upper_slope[j]);
                raw_grad[j] = upper * upper_slope[j];
            }
        }
        None => {
            for j in 0..d {
                let fit = -2.0 * coeff * residual[j];
                mean_grad[j] = grad[j] * target_std[j] + fit;
                grad[j] += fit / target_std[j];
            }
        }
    }
}

super::fast::with_widest_simd! {
    /// [`gaussian_fit_row_portable`] for the widest vector unit.
    pub fn gaussian_fit_row(
        out: (&[f32], &[f32]),
        next: &[f32],
        predicted: &mut [f32],
        target_norm: (&[f32], &[f32]),
        bounds: (&[f32], &[f32]),
        cache: (&mut [f32], &mut [f32], &mut [f32], &mut [f32]),
        terms: &mut [f32]
    ) => gaussian_fit_row_portable
}

super::fast::with_widest_simd! {
    /// [`squared_fit_row_portable`] for the widest vector unit.
    pub fn squared_fit_row(
        mean: &[f32],
        next: &[f32],
        predicted: &mut [f32],
        target_norm: (&[f32], &[f32]),
        residual: &mut [f32],
        terms: &mut [f32]
    ) => squared_fit_row_portable
}

super::fast::with_widest_simd! {
    /// [`fit_row_backward_portable`] for the widest vector unit.
    pub fn fit_row_backward(
        grad: &mut [f32],
        residual: &[f32],
        bounds: Option<(&[f32], &[f32], &[f32])>,
        target_std: &[f32],
        coeff: f32,
        out_grad: (&mut [f32], &mut [f32]),
        bound_grad: (&mut [f32], &mut [f32])
    ) => fit_row_backward_portable
}

/// Forward and backward through the whole rollout for rows `first..first + rows` of `member`:
/// adds the gradients into `grads` and returns the rows' share of the loss.
fn block_gradients(
    net: &PlainNet,
    c: &LossConstants,
    batch: &PlainBatch,
    (member, first, rows): (usize, usize, usize),
    grads: &mut PlainNet,
) -> f64 {
    let layout = &c.layout;
    let (s_dim, a_dim, c_dim) = (layout.state_dim, layout.action_dim, layout.context_dim);
    let d = net.output_dim;
    debug_assert_eq!(d, s_dim, "the model predicts the state change");
    let steps = batch.steps;
    let layers = &net.layers;
    let last = layers.len() - 1;
    let in_dim = layers[0].input;
    let out_dim = layers[last].output;
    let probabilistic = net.bounds.is_some();
    let coeff = 1.0 / (batch.rows * d * steps) as f32;
    let weights_of = |l: usize| {
        let size = layers[l].input * layers[l].output;
        &layers[l].weights[member * size..(member + 1) * size]
    };
    let biases_of =
        |l: usize| &layers[l].biases[member * layers[l].output..(member + 1) * layers[l].output];

    // Forward.
    let mut predicted = batch.states_of(s_dim, member, 0, first, rows).to_vec();
    let mut caches: Vec<StepCache> = Vec::with_capacity(steps);
    let mut loss = 0.0f64;
    let mut output = scratch(rows * out_dim);
    for step in 0..steps {
        let mut input = scratch(rows * in_dim);
        for (r, x) in input.chunks_exact_mut(in_dim).enumerate() {
            layout.write_input(
                &c.kept,
                &predicted[r * s_dim..(r + 1) * s_dim],
                c.use_context
                    .then(|| batch.context(c_dim, member, first + r)),
                batch.action(a_dim, member, step, first + r),
                x,
            );
            x.iter_mut()
                .zip(&c.input_mean)
                .zip(&c.input_std)
                .for_each(|((v, m), s)| *v = (*v - m) / s);
        }
        let mut hidden: Vec<Vec<f32>> = Vec::with_capacity(last);
        let mut hidden_slope = Vec::with_capacity(last);
        for l in 0..=last {
            let below: &[f32] = if l == 0 { &input } else { &hidden[l - 1] };
            let (fan_in, fan_out) = (layers[l].input, layers[l].output);
            if l == last {
                gemm_strided(
                    (rows, fan_out, fan_in),
                    &mut output,
                    false,
                    below,
                    (fan_in, 1),
                    weights_of(l),
                    (fan_out, 1),
                    gemm::Parallelism::None,
                );
                for row in output.chunks_exact_mut(fan_out) {
                    add_into(row, biases_of(l));
                }
            } else {
                let mut z = scratch(rows * fan_out);
                gemm_strided(
                    (rows, fan_out, fan_in),
                    &mut z,
                    false,
                    below,
                    (fan_in, 1),
                    weights_of(l),
                    (fan_out, 1),
                    gemm::Parallelism::None,
                );
                let mut slope = scratch(rows * fan_out);
                bias_swish_slope(&mut z, biases_of(l), &mut slope);
                hidden.push(z);
                hidden_slope.push(slope);
            }
        }
        let mut residual = scratch(rows * d);
        let (mut precision, mut upper_slope, mut lower_slope) = if probabilistic {
            (scratch(rows * d), scratch(rows * d), scratch(rows * d))
        } else {
            (Vec::new(), Vec::new(), Vec::new())
        };
        let next = batch.states_of(s_dim, member, step + 1, first, rows);
        let mut terms = scratch(rows * d);
        for r in 0..rows {
            let (o, row) = (&output[r * out_dim..(r + 1) * out_dim], r * d..(r + 1) * d);
            let p = &mut predicted[r * s_dim..(r + 1) * s_dim];
            match &net.bounds {
                Some((max, min)) => gaussian_fit_row(
                    (&o[..d], &o[d..]),
                    &next[r * s_dim..(r + 1) * s_dim],
                    p,
                    (&c.target_mean, &c.target_std),
                    (max, min),
                    (
                        &mut residual[row.clone()],
                        &mut precision[row.clone()],
                        &mut upper_slope[row.clone()],
                        &mut lower_slope[row.clone()],
                    ),
                    &mut terms[row],
                ),
                None => squared_fit_row(
                    &o[..d],
                    &next[r * s_dim..(r + 1) * s_dim],
                    p,
                    (&c.target_mean, &c.target_std),
                    &mut residual[row.clone()],
                    &mut terms[row],
                ),
            }
        }
        let step_loss = sum(&terms) as f64;
        recycle([terms]);
        let mut quaternion = Vec::new();
        if let Some(q) = layout.quaternion {
            quaternion.reserve(rows * 4);
            for p in predicted.chunks_exact_mut(s_dim) {
                quaternion.extend_from_slice(&p[q..q + 4]);
                let norm = p[q..q + 4].iter().map(|v| v * v).sum::<f32>().sqrt() + 1e-8;
                p[q..q + 4].iter_mut().for_each(|v| *v /= norm);
            }
        }
        loss += step_loss * coeff as f64;
        caches.push(StepCache {
            input,
            hidden,
            hidden_slope,
            residual,
            precision,
            upper_slope,
            lower_slope,
            quaternion,
        });
    }

    // Backward, last step first. `grad_next` is dL/dp_{i+1}, the predicted state after step i.
    // Gradients are added into this member's slices of `grads`.
    let PlainNet {
        layers: grad_layers,
        bounds: grad_bounds,
        ..
    } = grads;
    let (mut weights, mut biases): (Vec<&mut [f32]>, Vec<&mut [f32]>) = grad_layers
        .iter_mut()
        .map(|l| {
            let size = l.input * l.output;
            (
                &mut l.weights[member * size..(member + 1) * size],
                &mut l.biases[member * l.output..(member + 1) * l.output],
            )
        })
        .unzip();
    let mut no_bounds = (Vec::new(), Vec::new());
    let (max_logvar, min_logvar) = grad_bounds.as_mut().unwrap_or(&mut no_bounds);
    let mut grad_next = scratch(rows * s_dim);
    grad_next.fill(0.0);
    let mut grad_out = scratch(rows * out_dim);
    for step in (0..steps).rev() {
        let cache = &caches[step];
        // Through the renormalisation: y = q / (|q| + eps).
        if let Some(q) = layout.quaternion {
            if step + 1 < steps {
                for (g, raw) in grad_next
                    .chunks_exact_mut(s_dim)
                    .zip(cache.quaternion.chunks_exact(4))
                {
                    let norm = raw.iter().map(|v| v * v).sum::<f32>().sqrt();
                    let scale = 1.0 / (norm + 1e-8);
                    let dot: f32 = raw.iter().zip(&g[q..q + 4]).map(|(a, b)| a * b).sum();
                    let along = dot * scale * scale / norm.max(1e-20);
                    for (gv, rv) in g[q..q + 4].iter_mut().zip(raw) {
                        *gv = *gv * scale - rv * along;
                    }
                }
            }
        }
        // grad_next is now dL/du_i, u_i = p_i + mean sigma_t + mu_t; it becomes dL/dp_i below.
        let mut grad_pred = grad_next;
        for r in 0..rows {
            let row = r * d..(r + 1) * d;
            let out_row = &mut grad_out[r * out_dim..(r + 1) * out_dim];
            let (mean_grad, raw_grad) = out_row.split_at_mut(d);
            let bounds = probabilistic.then(|| {
                (
                    &cache.precision[row.clone()],
                    &cache.upper_slope[row.clone()],
                    &cache.lower_slope[row.clone()],
                )
            });
            fit_row_backward(
                &mut grad_pred[r * s_dim..(r + 1) * s_dim],
                &cache.residual[row.clone()],
                bounds,
                &c.target_std,
                coeff,
                (mean_grad, raw_grad),
                (&mut max_logvar[..], &mut min_logvar[..]),
            );
        }
        // Through the network.
        let mut delta = scratch(grad_out.len());
        delta.copy_from_slice(&grad_out);
        for l in (0..=last).rev() {
            let (fan_in, fan_out) = (layers[l].input, layers[l].output);
            let below: &[f32] = if l == 0 {
                &cache.input
            } else {
                &cache.hidden[l - 1]
            };
            // dW += below^T delta.
            gemm_strided(
                (fan_in, fan_out, rows),
                weights[l],
                true,
                below,
                (1, fan_in),
                &delta,
                (fan_out, 1),
                gemm::Parallelism::None,
            );
            for row in delta.chunks_exact(fan_out) {
                add_into(biases[l], row);
            }
            if l == 0 && step == 0 {
                break; // p_0 is recorded data: no gradient needed.
            }
            // delta W^T.
            let mut under = scratch(rows * fan_in);
            gemm_strided(
                (rows, fan_in, fan_out),
                &mut under,
                false,
                &delta,
                (fan_out, 1),
                weights_of(l),
                (1, fan_out),
                gemm::Parallelism::None,
            );
            if l > 0 {
                scale_by(&mut under, &cache.hidden_slope[l - 1]);
                recycle([std::mem::replace(&mut delta, under)]);
            } else {
                for (g_row, x_row) in grad_pred
                    .chunks_exact_mut(s_dim)
                    .zip(under.chunks_exact(fan_in))
                {
                    for (k, &i) in c.kept.iter().enumerate() {
                        g_row[i] += x_row[k] / c.input_std[k];
                    }
                }
                recycle([under]);
                break;
            }
        }
        recycle([delta]);
        grad_next = grad_pred;
    }
    recycle([output, grad_out, grad_next]);
    for cache in caches {
        recycle(
            [
                cache.input,
                cache.residual,
                cache.precision,
                cache.upper_slope,
                cache.lower_slope,
            ]
            .into_iter()
            .chain(cache.hidden)
            .chain(cache.hidden_slope),
        );
    }
    loss
}

/// Adam with burn's defaults and arithmetic (beta 0.9 / 0.999, epsilon 1e-5 scaled by the bias
/// correction), so that a plain-path run follows the burn one step for step.
#[derive(Debug, Clone)]
pub struct PlainAdam {
    beta_1: f32,
    beta_2: f32,
    epsilon: f32,
    time: i32,
    moment_1: PlainNet,
    moment_2: PlainNet,
}

impl PlainAdam {
    pub fn new(net: &PlainNet) -> Self {
        Self {
            beta_1: 0.9,
            beta_2: 0.999,
            epsilon: 1e-5,
            time: 0,
            moment_1: zeros_like(net),
            moment_2: zeros_like(net),
        }
    }

    pub fn step(&mut self, learning_rate: f64, net: &mut PlainNet, grads: &PlainNet) {
        self.time += 1;
        let (b1, b2) = (self.beta_1, self.beta_2);
        let correction_2 = (1.0 - b2.powi(self.time)).sqrt();
        let factor = correction_2 / (1.0 - b1.powi(self.time));
        let eps = self.epsilon * correction_2;
        let lr = learning_rate as f32;
        let params = arrays_mut(net);
        let m1 = arrays_mut(&mut self.moment_1);
        let m2 = arrays_mut(&mut self.moment_2);
        let g = arrays(grads);
        for (((p, m), v), g) in params.into_iter().zip(m1).zip(m2).zip(g) {
            for (((p, m), v), g) in p.iter_mut().zip(m.iter_mut()).zip(v.iter_mut()).zip(g) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *p -= lr * (*m * factor) / (v.sqrt() + eps);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::model::replay::ReplayBuffer;
    use crate::model::train::{burn_loss_and_gradients, gather_plain};
    use crate::model::{DynamicsModel, ModelConfig, ModelKind};

    /// Random quadruped-shaped episodes (unit quaternions, damage vectors of 0s and 1s).
    fn replay(seed: u64) -> ReplayBuffer {
        let layout = crate::test_robots::quadruped_layout();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut replay = ReplayBuffer::new(layout.state_dim, layout.action_dim, layout.context_dim);
        for episode in 0..3u64 {
            let context: Vec<f32> = (0..8)
                .map(|_| if rng.gen_bool(0.7) { 1.0 } else { 0.0 })
                .collect();
            let mut state: Vec<f32> = (0..26).map(|_| rng.gen_range(-1.0..1.0)).collect();
            layout.renormalise(&mut state);
            for _ in 0..40 {
                let action: Vec<f32> = (0..8).map(|_| rng.gen_range(-1.0..1.0)).collect();
                let mut next: Vec<f32> = state
                    .iter()
                    .map(|s| 0.9 * s + rng.gen_range(-0.2..0.2))
                    .collect();
                layout.renormalise(&mut next);
                replay
                    .push(episode, &state, &action, &next, &context)
                    .unwrap();
                state = next;
            }
        }
        replay
    }

    /// Largest |a - b| over an array, relative to the largest |b|.
    fn relative_gap(got: &[f32], want: &[f32]) -> f32 {
        assert_eq!(got.len(), want.len());
        let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-12);
        got.iter()
            .zip(want)
            .fold(0.0f32, |m, (a, b)| m.max((a - b).abs()))
            / scale
    }

    fn compare(kind: ModelKind, future_steps: usize) {
        let config = ModelConfig {
            kind,
            ensemble_size: 3,
            hidden: vec![32, 24],
            weight_decay: vec![1e-4, 2e-4, 3e-4],
            future_steps,
            ..ModelConfig::default()
        };
        let layout = crate::test_robots::quadruped_layout();
        let mut model = DynamicsModel::new(config.clone(), layout.clone()).unwrap();
        let replay = replay(3);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let width = model.input_dim();
        let input_norm = Normalizer {
            mean: (0..width).map(|_| rng.gen_range(-0.3..0.3)).collect(),
            std: (0..width).map(|_| rng.gen_range(0.5..2.0)).collect(),
        };
        let target_norm = Normalizer {
            mean: (0..26).map(|_| rng.gen_range(-0.05..0.05)).collect(),
            std: (0..26).map(|_| rng.gen_range(0.05..0.5)).collect(),
        };
        // Bounds near the outputs, so both soft bounds bend the log-variance.
        if config.probabilistic() {
            let mut plain = PlainNet::of(&model.net);
            plain.bounds = Some((
                (0..26).map(|_| rng.gen_range(-0.5..0.8)).collect(),
                (0..26).map(|_| rng.gen_range(-1.5..-0.6)).collect(),
            ));
            model.net = plain.to_net(&crate::model::dynamics::cpu_device());
        }
        let windows = replay.windows(future_steps);
        let members = config.members();
        // 37 windows per member, different for each member: not a multiple of the row blocks.
        let picks: Vec<&[_]> = (0..members).map(|b| &windows[5 * b..5 * b + 37]).collect();
        let (want_loss, want) =
            burn_loss_and_gradients(&model, &replay, &picks, &input_norm, &target_norm);
        let constants = LossConstants::new(&layout, config.use_damage, &input_norm, &target_norm);
        let batch = gather_plain(&replay, &picks, future_steps, config.use_damage);
        let (got_loss, got) = loss_and_gradients(&PlainNet::of(&model.net), &constants, &batch);
        assert!(
            ((got_loss - want_loss) / want_loss).abs() < 1e-5,
            "{kind:?} M = {future_steps}: loss {got_loss} against burn's {want_loss}"
        );
        for (l, (g, w)) in got.layers.iter().zip(&want.layers).enumerate() {
            let (dw, db) = (
                relative_gap(&g.weights, &w.weights),
                relative_gap(&g.biases, &w.biases),
            );
            assert!(
                dw < 1e-4 && db < 1e-4,
                "{kind:?} M = {future_steps}, layer {l}: weight gap {dw}, bias gap {db}"
            );
        }
        match (&got.bounds, &want.bounds) {
            (Some((gmax, gmin)), Some((wmax, wmin))) => {
                let (dmax, dmin) = (relative_gap(gmax, wmax), relative_gap(gmin, wmin));
                assert!(
                    dmax < 1e-4 && dmin < 1e-4,
                    "M = {future_steps}: bound gaps {dmax}, {dmin}"
                );
            }
            (None, None) => {}
            _ => panic!("one path has log-variance bounds and the other not"),
        }
    }

    #[test]
    fn gradients_match_burns_autodiff_through_the_m_step_rollout() {
        compare(ModelKind::Pe, 1);
        compare(ModelKind::Pe, 4);
        compare(ModelKind::Vanilla, 1);
        compare(ModelKind::Vanilla, 3);
    }

    #[test]
    fn adam_takes_burns_steps() {
        // Two parameters' trajectories under a fixed gradient sequence, against burn's Adam
        // formula written out: m_t / (1 - b1^t) / (sqrt(v_t / (1 - b2^t)) + eps).
        let mut net = PlainNet {
            members: 1,
            layers: vec![PlainLayer {
                input: 1,
                output: 2,
                weights: vec![0.5, -0.25],
                biases: vec![0.0, 0.0],
            }],
            output_dim: 2,
            bounds: None,
        };
        let mut adam = PlainAdam::new(&net);
        let (mut m, mut v, mut p) = ([0.0f64; 2], [0.0f64; 2], [0.5f64, -0.25]);
        for t in 1..=5 {
            let g = [0.1 * t as f64, -0.3 / t as f64];
            let mut grads = zeros_like(&net);
            grads.layers[0].weights = g.iter().map(|&v| v as f32).collect();
            adam.step(1e-2, &mut net, &grads);
            for i in 0..2 {
                m[i] = 0.9 * m[i] + 0.1 * g[i];
                v[i] = 0.999 * v[i] + 0.001 * g[i] * g[i];
                let (mh, vh) = (
                    m[i] / (1.0 - 0.9f64.powi(t)),
                    v[i] / (1.0 - 0.999f64.powi(t)),
                );
                p[i] -= 1e-2 * mh / (vh.sqrt() + 1e-5);
                assert!(
                    (net.layers[0].weights[i] as f64 - p[i]).abs() < 1e-6,
                    "step {t}, weight {i}: {} against {}",
                    net.layers[0].weights[i],
                    p[i]
                );
            }
        }
    }
}
