//! GrBAL (Nagabandi, Clavera et al., ICLR 2019): a deterministic MLP dynamics model meta-trained
//! with MAML so that a few SGD steps on the last K transitions of an episode adapt it to the
//! damage at hand. It never sees the damage vector: it has to infer the damage from experience.
//!
//! Meta-training: each sample is a window of K + M consecutive steps of one episode. The inner
//! loop takes `inner_steps` SGD steps on the one-step MSE of the first K steps, starting from the
//! meta weights; the outer loss is the one-step MSE of the adapted weights on the next M steps;
//! Adam steps the meta weights on it.
//!
//! Second-order MAML. burn cannot differentiate a gradient (no double backward), so the inner
//! gradient is written out as ordinary tensor operations (the MLP's backward pass by hand:
//! transposed matmuls and swish'), which burn's autodiff then differentiates like any other
//! forward computation: the outer gradient includes the inner step's Hessian terms. Tests check
//! the hand-written gradient against burn's autodiff. `first_order = true` detaches the inner
//! gradient (FOMAML).
//!
//! At run time ([`GrbalAdapter`]) the same inner steps run in plain Rust on the episode's last K
//! transitions before every plan, from the meta weights each time.

use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::activation::sigmoid;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::config::{ModelConfig, ModelKind};
use super::dynamics::{cpu_device, DynamicsModel};
use super::ensemble::swish;
use super::error::ModelError;
use super::fast::{matmul, FastEnsemble, PlainNet};
use super::layout::StateLayout;
use super::normalizer::Normalizer;
use super::replay::{ReplayBuffer, WindowStart};
use super::train::{
    fit_input_target_normalizers, normalised_rows, scalar, split_windows, EarlyStopping,
};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct GrbalConfig {
    /// K, the adaptation window: transitions the inner loop adapts on (at run time the episode's
    /// last K). Default 16 (the paper's).
    pub adaptation_window: usize,
    /// M: steps after the adaptation window that the meta-objective scores. Default 16.
    pub evaluation_window: usize,
    /// SGD step size of the inner loop, in normalised units. Default 0.01.
    pub inner_learning_rate: f64,
    /// Inner SGD steps (training and run time alike). Default 1.
    pub inner_steps: usize,
    /// Detach the inner gradient (first-order MAML) instead of differentiating through it.
    /// Default false.
    pub first_order: bool,
    /// Windows (tasks) per outer Adam step. Default 32.
    pub meta_batch_size: usize,
    /// Outer Adam learning rate. Default 1e-3.
    pub learning_rate: f64,
    /// Passes over the training windows per fit. Default 10.
    pub epochs: usize,
    /// Stop after this many epochs without a better validation loss; 0 disables. Default 3.
    pub patience: usize,
}

impl Default for GrbalConfig {
    fn default() -> Self {
        Self {
            adaptation_window: 16,
            evaluation_window: 16,
            inner_learning_rate: 0.01,
            inner_steps: 1,
            first_order: false,
            meta_batch_size: 32,
            learning_rate: 1e-3,
            epochs: 10,
            patience: 3,
        }
    }
}

impl GrbalConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (key, value) in [
            ("adaptation_window", self.adaptation_window),
            ("evaluation_window", self.evaluation_window),
            ("meta_batch_size", self.meta_batch_size),
            ("epochs", self.epochs),
        ] {
            if value == 0 {
                return Err(format!("`{key}` must be at least 1"));
            }
        }
        for (key, value) in [
            ("inner_learning_rate", self.inner_learning_rate),
            ("learning_rate", self.learning_rate),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(format!("`{key}` must be a finite, non-negative number"));
            }
        }
        if self.learning_rate == 0.0 {
            return Err("`learning_rate` must be positive".into());
        }
        Ok(())
    }

    /// The model GrBAL meta-trains: one deterministic MLP of `[model]`'s shape, no damage vector.
    /// Of `[model]` it uses `hidden`, `validation_fraction` and `seed`; its training is
    /// `[grbal]`'s (no weight decay: the inner and outer losses are plain one-step MSE).
    pub fn model_config(base: &ModelConfig) -> ModelConfig {
        ModelConfig {
            kind: ModelKind::Vanilla,
            use_damage: false,
            future_steps: 1,
            ..base.clone()
        }
    }
}

/// What one meta-training did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetaReport {
    pub epochs_run: usize,
    pub outer_steps: usize,
    /// One-step MSE (normalised units) on the validation windows' last M steps with the meta
    /// weights as they are, and after adapting on each window's first K steps.
    pub validation_mse_before: Option<f64>,
    pub validation_mse_adapted: Option<f64>,
    pub wall_seconds: f64,
}

/// Per-layer weights [T, in, out] and biases [T, 1, out] (T tasks, or 1 to broadcast).
#[derive(Clone)]
pub struct TaskParams {
    pub weights: Vec<Tensor<3>>,
    pub biases: Vec<Tensor<3>>,
}

/// Forward pass of the MLP on [T, N, in] inputs; keeps every layer's input and hidden
/// pre-activation for the hand-written backward pass.
struct Trace {
    inputs: Vec<Tensor<3>>,
    pre_activations: Vec<Tensor<3>>,
    output: Tensor<3>,
}

fn forward_traced(params: &TaskParams, x: Tensor<3>) -> Trace {
    let last = params.weights.len() - 1;
    let (mut inputs, mut pre_activations) = (Vec::new(), Vec::new());
    let mut h = x;
    for (l, (w, b)) in params.weights.iter().zip(&params.biases).enumerate() {
        inputs.push(h.clone());
        let z = h.matmul(w.clone()) + b.clone();
        if l < last {
            pre_activations.push(z.clone());
            h = swish(z);
        } else {
            h = z;
        }
    }
    Trace {
        inputs,
        pre_activations,
        output: h,
    }
}

pub fn forward(params: &TaskParams, x: Tensor<3>) -> Tensor<3> {
    forward_traced(params, x).output
}

/// Per-task one-step MSE (mean over rows and dimensions), [T].
pub fn task_mse(params: &TaskParams, x: Tensor<3>, target: Tensor<3>) -> Tensor<1> {
    let [t, _, _] = target.dims();
    (forward(params, x) - target)
        .square()
        .mean_dim(2)
        .mean_dim(1)
        .reshape([t])
}

/// The gradient of each task's MSE with respect to its own weights, as differentiable tensor
/// operations (the MLP's backward pass by hand): d/dy = 2 (y - target) / (N D); for each layer
/// from the top, dW = a^T delta, db = sum over rows of delta, and below it
/// delta' = (delta W^T) * swish'(z) with swish'(z) = s (1 + z (1 - s)), s = sigmoid(z).
pub fn mse_gradients(params: &TaskParams, x: Tensor<3>, target: Tensor<3>) -> TaskParams {
    let trace = forward_traced(params, x);
    let [_, n, d] = target.dims();
    let mut delta = (trace.output - target).mul_scalar(2.0 / (n * d) as f64);
    let layers = params.weights.len();
    let (mut weights, mut biases) = (Vec::with_capacity(layers), Vec::with_capacity(layers));
    for l in (0..layers).rev() {
        weights.push(
            trace.inputs[l]
                .clone()
                .swap_dims(1, 2)
                .matmul(delta.clone()),
        );
        biases.push(delta.clone().sum_dim(1));
        if l > 0 {
            let z = trace.pre_activations[l - 1].clone();
            let s = sigmoid(z.clone());
            let slope = s.clone() * ((z * (s.neg() + 1.0)) + 1.0);
            delta = delta.matmul(params.weights[l].clone().swap_dims(1, 2)) * slope;
        }
    }
    weights.reverse();
    biases.reverse();
    TaskParams { weights, biases }
}

/// The inner loop: `steps` SGD steps of size `lr` on (x, target) from `params`, one set of
/// weights per task. With `first_order`, the gradients are detached.
pub fn adapt(
    params: &TaskParams,
    x: Tensor<3>,
    target: Tensor<3>,
    lr: f64,
    steps: usize,
    first_order: bool,
) -> TaskParams {
    let [tasks, _, _] = x.dims();
    let mut adapted = TaskParams {
        weights: params
            .weights
            .iter()
            .map(|w| w.clone().repeat_dim(0, tasks))
            .collect(),
        biases: params
            .biases
            .iter()
            .map(|b| b.clone().repeat_dim(0, tasks))
            .collect(),
    };
    for _ in 0..steps {
        let grads = mse_gradients(&adapted, x.clone(), target.clone());
        let step = |p: Tensor<3>, g: Tensor<3>| {
            p - if first_order { g.detach() } else { g }.mul_scalar(lr)
        };
        adapted = TaskParams {
            weights: adapted
                .weights
                .into_iter()
                .zip(grads.weights)
                .map(|(p, g)| step(p, g))
                .collect(),
            biases: adapted
                .biases
                .into_iter()
                .zip(grads.biases)
                .map(|(p, g)| step(p, g))
                .collect(),
        };
    }
    adapted
}

fn params_of(model_net: &super::ensemble::EnsembleNet) -> TaskParams {
    TaskParams {
        weights: model_net.weights.iter().map(|w| w.val()).collect(),
        biases: model_net.biases.iter().map(|b| b.val()).collect(),
    }
}

/// Windows gathered into normalised tensors: (x, target) of the adaptation part [T, K, .] and of
/// the evaluation part [T, M, .].
struct MetaBatch {
    adapt_x: Tensor<3>,
    adapt_y: Tensor<3>,
    eval_x: Tensor<3>,
    eval_y: Tensor<3>,
}

fn gather(
    layout: &StateLayout,
    norms: (&Normalizer, &Normalizer),
    replay: &ReplayBuffer,
    windows: &[WindowStart],
    k: usize,
    m: usize,
    device: &Device,
) -> MetaBatch {
    let t = windows.len();
    let (width, d) = (layout.input_dim(false), layout.state_dim);
    let (mut adapt, mut eval) = ((Vec::new(), Vec::new()), (Vec::new(), Vec::new()));
    for w in windows {
        normalised_rows(
            layout,
            norms,
            replay,
            w.segment,
            w.step..w.step + k,
            &mut adapt,
        );
        normalised_rows(
            layout,
            norms,
            replay,
            w.segment,
            w.step + k..w.step + k + m,
            &mut eval,
        );
    }
    let ((ax, ay), (ex, ey)) = (adapt, eval);
    let tensor = |v: Vec<f32>, rows: usize, cols: usize| {
        Tensor::<3>::from_data(TensorData::new(v, [t, rows, cols]), device)
    };
    MetaBatch {
        adapt_x: tensor(ax, k, width),
        adapt_y: tensor(ay, k, d),
        eval_x: tensor(ex, m, width),
        eval_y: tensor(ey, m, d),
    }
}

/// Mean one-step MSE (normalised units) on the last M steps of each window: with the meta
/// weights as they are, and after adapting them on the window's first K steps.
pub fn adaptation_errors(
    model: &DynamicsModel,
    config: &GrbalConfig,
    replay: &ReplayBuffer,
    windows: &[WindowStart],
) -> (f64, f64) {
    let device = cpu_device();
    let params = params_of(&model.net);
    let norms = (&model.input_norm, &model.target_norm);
    let (k, m) = (config.adaptation_window, config.evaluation_window);
    let (mut before, mut after, mut count) = (0.0, 0.0, 0.0);
    for chunk in windows.chunks(256) {
        let batch = gather(&model.layout, norms, replay, chunk, k, m, &device);
        let adapted = adapt(
            &params,
            batch.adapt_x,
            batch.adapt_y,
            config.inner_learning_rate,
            config.inner_steps,
            true,
        );
        let sum = |t: Tensor<1>| scalar(&t.sum());
        before += sum(task_mse(
            &params,
            batch.eval_x.clone(),
            batch.eval_y.clone(),
        ));
        after += sum(task_mse(&adapted, batch.eval_x, batch.eval_y));
        count += chunk.len() as f64;
    }
    (before / count, after / count)
}

/// Meta-trains `model` (built from [`GrbalConfig::model_config`]) on every window of K + M steps
/// in `replay`, continuing from its weights; refits the normalisers. Keeps the epoch with the
/// best adapted validation MSE.
pub fn meta_fit(
    model: &mut DynamicsModel,
    config: &GrbalConfig,
    replay: &ReplayBuffer,
) -> Result<MetaReport, ModelError> {
    let began = Instant::now();
    config.validate().map_err(ModelError::Config)?;
    if model.config.probabilistic() || model.config.use_damage || model.members() != 1 {
        return Err(ModelError::Config(
            "GrBAL meta-trains one deterministic MLP without the damage vector".into(),
        ));
    }
    let layout = model.layout.clone();
    if (replay.state_dim, replay.action_dim) != (layout.state_dim, layout.action_dim) {
        return Err(ModelError::Dimension {
            what: "replay state/action",
            got: replay.state_dim,
            expected: layout.state_dim,
        });
    }
    let (k, m) = (config.adaptation_window, config.evaluation_window);
    let mut rng = ChaCha8Rng::seed_from_u64(
        model.config.seed ^ model.fits.wrapping_mul(0x9e37_79b9_7f4a_7c15),
    );
    let (mut train, validation) = split_windows(
        replay.windows(k + m),
        k + m,
        model.config.validation_fraction,
        &mut rng,
    );
    if train.len() < 2 {
        return Err(ModelError::NotEnoughData {
            windows: train.len(),
            steps: k + m,
            needed: 2,
        });
    }
    let (input_norm, target_norm) = fit_input_target_normalizers(&layout, false, replay);
    model.input_norm = input_norm;
    model.target_norm = target_norm;

    let device = cpu_device().autodiff();
    let mut net = model.net.clone().to_device(&device).train();
    let mut optimizer = AdamConfig::new().init();
    let mut report = MetaReport {
        epochs_run: 0,
        outer_steps: 0,
        validation_mse_before: None,
        validation_mse_adapted: None,
        wall_seconds: 0.0,
    };
    let mut stopping = EarlyStopping::new(config.patience);
    for epoch in 1..=config.epochs {
        train.shuffle(&mut rng);
        let mut epoch_loss = 0.0;
        let mut batches = 0;
        for tasks in train.chunks(config.meta_batch_size) {
            let batch = gather(
                &layout,
                (&model.input_norm, &model.target_norm),
                replay,
                tasks,
                k,
                m,
                &device,
            );
            let params = params_of(&net);
            let adapted = adapt(
                &params,
                batch.adapt_x,
                batch.adapt_y,
                config.inner_learning_rate,
                config.inner_steps,
                config.first_order,
            );
            let loss = task_mse(&adapted, batch.eval_x, batch.eval_y).mean();
            let value = scalar(&loss);
            if !value.is_finite() {
                return Err(ModelError::Diverged(format!(
                    "meta-loss became {value} in epoch {epoch}"
                )));
            }
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            net = optimizer.step(config.learning_rate, net, grads);
            epoch_loss += value;
            batches += 1;
            report.outer_steps += 1;
        }
        report.epochs_run = epoch;
        let score = if validation.is_empty() {
            epoch_loss / batches as f64
        } else {
            let trial = DynamicsModel {
                net: net.valid(),
                ..model.clone()
            };
            adaptation_errors(&trial, config, replay, &validation).1
        };
        if stopping.should_stop(epoch, score, || net.clone()) {
            break;
        }
    }
    model.net = stopping.into_best().valid();
    model.fits += 1;
    if !validation.is_empty() {
        let (before, after) = adaptation_errors(model, config, replay, &validation);
        report.validation_mse_before = Some(before);
        report.validation_mse_adapted = Some(after);
    }
    report.wall_seconds = began.elapsed().as_secs_f64();
    Ok(report)
}

/// The run-time half of GrBAL: the meta weights in plain arrays and the inner loop in plain Rust
/// (K rows through a small MLP: well under a millisecond, see BENCHMARKS.md), producing the
/// fast-path model the planner uses for one step.
#[derive(Debug, Clone)]
pub struct GrbalAdapter {
    meta: PlainNet,
    input_norm: Normalizer,
    target_norm: Normalizer,
    layout: StateLayout,
    kept: Vec<usize>,
    learning_rate: f32,
    steps: usize,
}

impl GrbalAdapter {
    pub fn new(model: &DynamicsModel, config: &GrbalConfig) -> Self {
        Self {
            meta: PlainNet::of(&model.net),
            input_norm: model.input_norm.clone(),
            target_norm: model.target_norm.clone(),
            kept: model.layout.kept_inputs(),
            layout: model.layout.clone(),
            learning_rate: config.inner_learning_rate as f32,
            steps: config.inner_steps,
        }
    }

    /// The meta weights after the inner steps on the `rows` transitions given (states, actions,
    /// next states back to back); the caller picks which (at run time, the episode's last K).
    pub fn adapted_weights(
        &self,
        states: &[f32],
        actions: &[f32],
        next_states: &[f32],
        rows: usize,
    ) -> Result<PlainNet, ModelError> {
        let (s, a) = (self.layout.state_dim, self.layout.action_dim);
        if states.len() != rows * s || next_states.len() != rows * s || actions.len() != rows * a {
            return Err(ModelError::Dimension {
                what: "adaptation transitions",
                got: states.len(),
                expected: rows * s,
            });
        }
        let mut net = self.meta.clone();
        if rows == 0 || self.steps == 0 || self.learning_rate == 0.0 {
            return Ok(net);
        }
        let width = self.layout.input_dim(false);
        let mut x = vec![0.0; rows * width];
        let mut y = vec![0.0; rows * s];
        for r in 0..rows {
            let row = &mut x[r * width..(r + 1) * width];
            self.layout.write_input(
                &self.kept,
                &states[r * s..(r + 1) * s],
                None,
                &actions[r * a..(r + 1) * a],
                row,
            );
            for ((v, m), sd) in row
                .iter_mut()
                .zip(&self.input_norm.mean)
                .zip(&self.input_norm.std)
            {
                *v = (*v - m) / sd;
            }
            for j in 0..s {
                y[r * s + j] =
                    (next_states[r * s + j] - states[r * s + j] - self.target_norm.mean[j])
                        / self.target_norm.std[j];
            }
        }
        if let Some(index) = x.iter().chain(&y).position(|v| !v.is_finite()) {
            return Err(ModelError::NotFinite {
                what: "adaptation transitions",
                index,
            });
        }
        for _ in 0..self.steps {
            let (dw, db) = plain_mse_gradients(&net, &x, &y, rows);
            for ((layer, dw), db) in net.layers.iter_mut().zip(dw).zip(db) {
                layer
                    .weights
                    .iter_mut()
                    .zip(&dw)
                    .for_each(|(w, g)| *w -= self.learning_rate * g);
                layer
                    .biases
                    .iter_mut()
                    .zip(&db)
                    .for_each(|(b, g)| *b -= self.learning_rate * g);
            }
        }
        Ok(net)
    }

    /// The adapted model on the fast path.
    pub fn adapt(
        &self,
        states: &[f32],
        actions: &[f32],
        next_states: &[f32],
        rows: usize,
    ) -> Result<FastEnsemble, ModelError> {
        let net = self.adapted_weights(states, actions, next_states, rows)?;
        Ok(FastEnsemble::from_plain(
            net,
            &self.input_norm,
            &self.target_norm,
            &self.layout,
            false,
        ))
    }

    /// The meta weights themselves (no adaptation) on the fast path.
    pub fn unadapted(&self) -> FastEnsemble {
        FastEnsemble::from_plain(
            self.meta.clone(),
            &self.input_norm,
            &self.target_norm,
            &self.layout,
            false,
        )
    }

    pub fn layout(&self) -> &StateLayout {
        &self.layout
    }

    /// The meta weights in normalised units.
    pub fn meta_weights(&self) -> &PlainNet {
        &self.meta
    }
}

/// The hand-written MSE gradient of [`mse_gradients`] for one task in plain arrays:
/// (dW per layer [in][out], db per layer [out]).
pub fn plain_mse_gradients(
    net: &PlainNet,
    x: &[f32],
    y: &[f32],
    rows: usize,
) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let layers = net.layers.len();
    let mut inputs: Vec<Vec<f32>> = Vec::with_capacity(layers);
    let mut pre: Vec<Vec<f32>> = Vec::with_capacity(layers);
    let mut h = x.to_vec();
    for (l, layer) in net.layers.iter().enumerate() {
        let mut z = vec![0.0; rows * layer.output];
        matmul(rows, layer.output, layer.input, &h, &layer.weights, &mut z);
        for row in z.chunks_exact_mut(layer.output) {
            row.iter_mut().zip(&layer.biases).for_each(|(v, b)| *v += b);
        }
        inputs.push(std::mem::take(&mut h));
        if l + 1 < layers {
            h = z.iter().map(|&v| v / (1.0 + (-v).exp())).collect();
            pre.push(z);
        } else {
            h = z;
        }
    }
    let d = net.output_dim;
    let scale = 2.0 / (rows * d) as f32;
    let mut delta: Vec<f32> = h.iter().zip(y).map(|(p, t)| (p - t) * scale).collect();
    let (mut dws, mut dbs) = (vec![Vec::new(); layers], vec![Vec::new(); layers]);
    for l in (0..layers).rev() {
        let layer = &net.layers[l];
        let (fan_in, fan_out) = (layer.input, layer.output);
        let input_t = transpose(&inputs[l], rows, fan_in);
        let mut dw = vec![0.0; fan_in * fan_out];
        matmul(fan_in, fan_out, rows, &input_t, &delta, &mut dw);
        let mut db = vec![0.0; fan_out];
        for row in delta.chunks_exact(fan_out) {
            db.iter_mut().zip(row).for_each(|(g, v)| *g += v);
        }
        dws[l] = dw;
        dbs[l] = db;
        if l > 0 {
            let w_t = transpose(&layer.weights, fan_in, fan_out);
            let mut below = vec![0.0; rows * fan_in];
            matmul(rows, fan_in, fan_out, &delta, &w_t, &mut below);
            for (v, &z) in below.iter_mut().zip(&pre[l - 1]) {
                let s = 1.0 / (1.0 + (-z).exp());
                *v *= s * (1.0 + z * (1.0 - s));
            }
            delta = below;
        }
    }
    (dws, dbs)
}

fn transpose(a: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut t = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            t[c * rows + r] = a[r * cols + c];
        }
    }
    t
}
