//! ReBAL (Nagabandi, Clavera et al., ICLR 2019): a recurrent dynamics model. An LSTM reads the
//! episode one transition at a time, (state, action) at step t, and a feed-forward head predicts
//! the change of the state from the LSTM's output and the same (state, action). What the episode
//! has shown so far (how the damaged robot really moved) lives in the hidden state, so the model
//! adapts without gradient steps. It never sees the damage vector.
//!
//! Training is truncated backpropagation through time: sequences of
//! `window * windows_per_sequence` consecutive steps are cut from each recorded segment (at a
//! random offset every epoch) and processed window by window with the hidden state carried from
//! one window to the next but gradients stopped at window boundaries, so the model learns to use
//! a history longer than one window, as at run time, where the hidden state runs along the whole
//! episode. The last `validation_fraction` of every segment is held out; its score is the one-step
//! error there with the hidden state carried from the segment's start (the run-time condition).
//!
//! At run time [`FastRecurrent`] runs the same cell in plain arrays with `gemm`, for the planner's
//! thousands of rows per step; the recurrent state of a row is (h, c), 2 x `hidden_units` floats.

use std::path::Path;
use std::time::Instant;

use burn::module::Param;
use burn::optim::{AdamConfig, GradientsParams};
use burn::prelude::*;
use burn::tensor::activation::sigmoid;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};

use super::checkpoint::{header, read_f32, read_header, serialize_f32, write_atomic};
use super::dynamics::cpu_device;
use super::ensemble::swish;
use super::error::ModelError;
use super::fast::{bias_swish, fast_exp, matmul};
use super::layout::StateLayout;
use super::normalizer::Normalizer;
use super::replay::ReplayBuffer;
use super::train::{fit_input_target_normalizers, normalised_rows, scalar, EarlyStopping};

pub const FORMAT: &str = "hobble-recurrent-model";
pub const FORMAT_VERSION: u32 = 1;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RebalConfig {
    /// LSTM units. Default 256 (the paper's).
    pub hidden_units: usize,
    /// Hidden widths of the head (swish after each). Default [200].
    pub head_hidden: Vec<usize>,
    /// The adaptation window: steps per truncated-BPTT window, the farthest back a gradient
    /// reaches. Default 16.
    pub window: usize,
    /// Windows per training sequence, run back to back with the hidden state carried. Default 8.
    pub windows_per_sequence: usize,
    /// Sequences per gradient step. Default 32.
    pub batch_size: usize,
    /// Adam learning rate. Default 1e-3.
    pub learning_rate: f64,
    /// Passes over the sequences per fit. Default 20.
    pub epochs: usize,
    /// Stop after this many epochs without a better validation loss; 0 disables. Default 5.
    pub patience: usize,
    /// Share of every segment (its last steps) held out for validation. Default 0.1.
    pub validation_fraction: f64,
    /// Seed of initialisation and sequence offsets; the experiment runner sets it to the run's seed.
    pub seed: u64,
}

impl Default for RebalConfig {
    fn default() -> Self {
        Self {
            hidden_units: 256,
            head_hidden: vec![200],
            window: 16,
            windows_per_sequence: 8,
            batch_size: 32,
            learning_rate: 1e-3,
            epochs: 20,
            patience: 5,
            validation_fraction: 0.1,
            seed: 0,
        }
    }
}

impl RebalConfig {
    pub fn validate(&self) -> Result<(), String> {
        for (key, value) in [
            ("hidden_units", self.hidden_units),
            ("window", self.window),
            ("windows_per_sequence", self.windows_per_sequence),
            ("batch_size", self.batch_size),
            ("epochs", self.epochs),
        ] {
            if value == 0 {
                return Err(format!("`{key}` must be at least 1"));
            }
        }
        if self.head_hidden.contains(&0) {
            return Err("`head_hidden` widths must be positive".into());
        }
        if !(self.learning_rate.is_finite() && self.learning_rate > 0.0) {
            return Err("`learning_rate` must be a positive number".into());
        }
        if !(0.0..1.0).contains(&self.validation_fraction) {
            return Err("`validation_fraction` must be in [0, 1)".into());
        }
        Ok(())
    }

    /// Steps of one training sequence.
    pub fn sequence_steps(&self) -> usize {
        self.window * self.windows_per_sequence
    }
}

/// The LSTM cell (gates i, f, g, o side by side in 4H columns) and the head, in burn.
#[derive(Module, Debug)]
pub struct RecurrentNet {
    /// [in, 4H]
    pub input_weight: Param<Tensor<2>>,
    /// [H, 4H]
    pub hidden_weight: Param<Tensor<2>>,
    /// [1, 4H]
    pub gate_bias: Param<Tensor<2>>,
    /// Head layers [H + in, ..] .. [.., D], biases [1, out].
    pub head_weights: Vec<Param<Tensor<2>>>,
    pub head_biases: Vec<Param<Tensor<2>>>,
}

impl RecurrentNet {
    /// Weights from a normal truncated at 2 std, std = 1 / sqrt(fan in); biases 0 except the
    /// forget gate's, 1 (so the cell remembers by default). Seeded.
    pub fn init(
        input_dim: usize,
        output_dim: usize,
        config: &RebalConfig,
        device: &Device,
    ) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        let mut matrix = |rows: usize, cols: usize, fan_in: usize| {
            let std = 1.0 / (fan_in as f64).sqrt();
            let normal = Normal::new(0.0, std).expect("positive std");
            let values: Vec<f32> = (0..rows * cols)
                .map(|_| loop {
                    let v: f64 = normal.sample(&mut rng);
                    if v.abs() <= 2.0 * std {
                        break v as f32;
                    }
                })
                .collect();
            Param::from_tensor(Tensor::<2>::from_data(
                TensorData::new(values, [rows, cols]),
                device,
            ))
        };
        let h = config.hidden_units;
        let input_weight = matrix(input_dim, 4 * h, input_dim + h);
        let hidden_weight = matrix(h, 4 * h, input_dim + h);
        let mut bias = vec![0.0f32; 4 * h];
        bias[h..2 * h].iter_mut().for_each(|b| *b = 1.0);
        let gate_bias = Param::from_tensor(Tensor::<2>::from_data(
            TensorData::new(bias, [1, 4 * h]),
            device,
        ));
        let (mut head_weights, mut head_biases) = (Vec::new(), Vec::new());
        let mut width = h + input_dim;
        for &out in config
            .head_hidden
            .iter()
            .chain(std::iter::once(&output_dim))
        {
            head_weights.push(matrix(width, out, width));
            head_biases.push(Param::from_tensor(Tensor::<2>::zeros([1, out], device)));
            width = out;
        }
        Self {
            input_weight,
            hidden_weight,
            gate_bias,
            head_weights,
            head_biases,
        }
    }

    pub fn hidden_units(&self) -> usize {
        self.hidden_weight.dims()[0]
    }

    /// One step: normalised input x [N, in] and state (h, c) [N, H] -> (normalised predicted
    /// change [N, D], h', c').
    pub fn step(
        &self,
        x: Tensor<2>,
        h: Tensor<2>,
        c: Tensor<2>,
    ) -> (Tensor<2>, Tensor<2>, Tensor<2>) {
        let units = self.hidden_units();
        let gates = x.clone().matmul(self.input_weight.val())
            + h.matmul(self.hidden_weight.val())
            + self.gate_bias.val();
        let gate = |k: usize| gates.clone().narrow(1, k * units, units);
        let (i, f, g, o) = (
            sigmoid(gate(0)),
            sigmoid(gate(1)),
            gate(2).tanh(),
            sigmoid(gate(3)),
        );
        let c = f * c + i * g;
        let h = o * c.clone().tanh();
        let mut y = Tensor::cat(vec![h.clone(), x], 1);
        let last = self.head_weights.len() - 1;
        for (l, (w, b)) in self.head_weights.iter().zip(&self.head_biases).enumerate() {
            y = y.matmul(w.val()) + b.val();
            if l < last {
                y = swish(y);
            }
        }
        (y, h, c)
    }
}

/// The trained ReBAL model: network, normalisers, configuration and layout.
#[derive(Debug, Clone)]
pub struct RecurrentModel {
    pub config: RebalConfig,
    pub layout: StateLayout,
    pub net: RecurrentNet,
    /// Over (kept state, action).
    pub input_norm: Normalizer,
    /// Over the one-step change of the state.
    pub target_norm: Normalizer,
    pub fits: u64,
}

/// What one fit did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecurrentReport {
    pub epochs_run: usize,
    pub gradient_steps: usize,
    pub train_sequences: usize,
    /// One-step MSE (normalised units) on the held-out tails, hidden state carried from each
    /// segment's start.
    pub validation_mse: Option<f64>,
    pub wall_seconds: f64,
}

impl RecurrentModel {
    pub fn new(config: RebalConfig, layout: StateLayout) -> Result<Self, ModelError> {
        config.validate().map_err(ModelError::Config)?;
        layout.validate().map_err(ModelError::Config)?;
        let input_dim = layout.input_dim(false);
        let net = RecurrentNet::init(input_dim, layout.state_dim, &config, &cpu_device());
        Ok(Self {
            input_norm: Normalizer::identity(input_dim),
            target_norm: Normalizer::identity(layout.state_dim),
            config,
            layout,
            net,
            fits: 0,
        })
    }

    /// Normalised inputs and targets of a whole segment, [len, in] and [len, D].
    fn segment_rows(&self, replay: &ReplayBuffer, segment: usize) -> (Vec<f32>, Vec<f32>) {
        let len = replay.segments()[segment].len(replay.action_dim);
        let mut rows = (Vec::new(), Vec::new());
        normalised_rows(
            &self.layout,
            (&self.input_norm, &self.target_norm),
            replay,
            segment,
            0..len,
            &mut rows,
        );
        rows
    }

    /// Per-step squared error (normalised units, mean over dimensions) along every segment of
    /// `replay`, the hidden state carried from the segment's start, on the fast path the planner
    /// uses: `errors[s][t]`.
    pub fn episode_errors(&self, replay: &ReplayBuffer) -> Vec<Vec<f64>> {
        let fast = FastRecurrent::from_model(self);
        let (s, a, l) = (
            self.layout.state_dim,
            self.layout.action_dim,
            fast.latent_dim(),
        );
        let mut out = Vec::new();
        for (segment, seg) in replay.segments().iter().enumerate() {
            let steps = seg.len(a);
            let (mut latent, mut next_latent, mut predicted) =
                (vec![0.0; l], vec![0.0; l], vec![0.0; s]);
            let mut errors = Vec::with_capacity(steps);
            for t in 0..steps {
                let (state, next) = (replay.state(segment, t), replay.state(segment, t + 1));
                if fast
                    .step(
                        state,
                        &latent,
                        replay.action(segment, t),
                        1,
                        &mut predicted,
                        &mut next_latent,
                    )
                    .is_err()
                {
                    errors.push(f64::INFINITY);
                    continue;
                }
                std::mem::swap(&mut latent, &mut next_latent);
                let error = (0..s)
                    .map(|j| (((predicted[j] - next[j]) / self.target_norm.std[j]) as f64).powi(2))
                    .sum::<f64>()
                    / s as f64;
                errors.push(error);
            }
            out.push(errors);
        }
        out
    }

    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        write_atomic(path, &self.to_bytes()?)
    }

    pub fn to_bytes(&self) -> Result<Vec<u8>, ModelError> {
        let fail = |message: String| ModelError::Checkpoint {
            path: "<memory>".into(),
            message,
        };
        let values2 = |t: &Param<Tensor<2>>| (t.dims().to_vec(), param_values(t));
        let mut tensors = Vec::new();
        for (name, p) in [
            ("lstm.input_weight", &self.net.input_weight),
            ("lstm.hidden_weight", &self.net.hidden_weight),
            ("lstm.bias", &self.net.gate_bias),
        ] {
            let (shape, v) = values2(p);
            tensors.push((name.to_string(), shape, v));
        }
        for (l, (w, b)) in self
            .net
            .head_weights
            .iter()
            .zip(&self.net.head_biases)
            .enumerate()
        {
            let (shape, v) = values2(w);
            tensors.push((format!("head.{l}.weight"), shape, v));
            let (shape, v) = values2(b);
            tensors.push((format!("head.{l}.bias"), shape, v));
        }
        for (name, v) in [
            ("input_norm.mean", &self.input_norm.mean),
            ("input_norm.std", &self.input_norm.std),
            ("target_norm.mean", &self.target_norm.mean),
            ("target_norm.std", &self.target_norm.std),
        ] {
            tensors.push((name.to_string(), vec![v.len()], v.clone()));
        }
        let metadata = header(
            FORMAT,
            FORMAT_VERSION,
            &self.config,
            &self.layout,
            self.fits,
        )
        .map_err(fail)?;
        serialize_f32(&tensors, metadata).map_err(fail)
    }

    pub fn load(path: &Path) -> Result<Self, ModelError> {
        let fail = |message: String| ModelError::Checkpoint {
            path: path.display().to_string(),
            message,
        };
        let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
            path: path.display().to_string(),
            source,
        })?;
        let (config, layout, fits): (RebalConfig, StateLayout, u64) =
            read_header(&bytes, FORMAT, FORMAT_VERSION).map_err(fail)?;
        config
            .validate()
            .map_err(|e| fail(format!("config: {e}")))?;
        let tensors = SafeTensors::deserialize(&bytes).map_err(|e| fail(e.to_string()))?;
        let device = cpu_device();
        let param = |name: &str, shape: [usize; 2]| -> Result<Param<Tensor<2>>, ModelError> {
            let v = read_f32(&tensors, name, &shape).map_err(fail)?;
            Ok(Param::from_tensor(Tensor::<2>::from_data(
                TensorData::new(v, shape),
                &device,
            )))
        };
        let (input_dim, d, h) = (
            layout.input_dim(false),
            layout.state_dim,
            config.hidden_units,
        );
        let (mut head_weights, mut head_biases) = (Vec::new(), Vec::new());
        let mut width = h + input_dim;
        for (l, &out) in config
            .head_hidden
            .iter()
            .chain(std::iter::once(&d))
            .enumerate()
        {
            head_weights.push(param(&format!("head.{l}.weight"), [width, out])?);
            head_biases.push(param(&format!("head.{l}.bias"), [1, out])?);
            width = out;
        }
        let net = RecurrentNet {
            input_weight: param("lstm.input_weight", [input_dim, 4 * h])?,
            hidden_weight: param("lstm.hidden_weight", [h, 4 * h])?,
            gate_bias: param("lstm.bias", [1, 4 * h])?,
            head_weights,
            head_biases,
        };
        let vector = |name: &str, n: usize| read_f32(&tensors, name, &[n]).map_err(fail);
        let input_norm = Normalizer {
            mean: vector("input_norm.mean", input_dim)?,
            std: vector("input_norm.std", input_dim)?,
        };
        let target_norm = Normalizer {
            mean: vector("target_norm.mean", d)?,
            std: vector("target_norm.std", d)?,
        };
        if input_norm
            .std
            .iter()
            .chain(&target_norm.std)
            .any(|s| *s <= 0.0)
        {
            return Err(fail("a normaliser std is not positive".into()));
        }
        Ok(Self {
            config,
            layout,
            net,
            input_norm,
            target_norm,
            fits,
        })
    }
}

/// Trains the model on every segment of `replay`, continuing from its weights; refits the
/// normalisers. Keeps the epoch with the best validation error.
pub fn fit(
    model: &mut RecurrentModel,
    replay: &ReplayBuffer,
) -> Result<RecurrentReport, ModelError> {
    let began = Instant::now();
    let config = model.config.clone();
    let layout = model.layout.clone();
    if (replay.state_dim, replay.action_dim) != (layout.state_dim, layout.action_dim) {
        return Err(ModelError::Dimension {
            what: "replay state/action",
            got: replay.state_dim,
            expected: layout.state_dim,
        });
    }
    let (input_norm, target_norm) = fit_input_target_normalizers(&layout, false, replay);
    model.input_norm = input_norm;
    model.target_norm = target_norm;
    let (width, d, units) = (
        layout.input_dim(false),
        layout.state_dim,
        config.hidden_units,
    );
    let (window, steps) = (config.window, config.sequence_steps());
    // Every segment's rows; its first `train_len` steps train, the rest validate.
    let rows: Vec<(Vec<f32>, Vec<f32>)> = (0..replay.segments().len())
        .map(|s| model.segment_rows(replay, s))
        .collect();
    let train_len =
        |len: usize| len - ((len as f64 * config.validation_fraction).ceil() as usize).min(len);
    let has_validation = config.validation_fraction > 0.0
        && rows
            .iter()
            .any(|(x, _)| train_len(x.len() / width) < x.len() / width);

    let mut rng =
        ChaCha8Rng::seed_from_u64(config.seed ^ model.fits.wrapping_mul(0x9e37_79b9_7f4a_7c15));
    let device = cpu_device().autodiff();
    let mut net = model.net.clone().to_device(&device).train();
    let mut optimizer = AdamConfig::new().init();
    let mut report = RecurrentReport {
        epochs_run: 0,
        gradient_steps: 0,
        train_sequences: 0,
        validation_mse: None,
        wall_seconds: 0.0,
    };
    let mut stopping = EarlyStopping::new(config.patience);
    for epoch in 1..=config.epochs {
        // Sequences (segment, first step) at this epoch's offset (or at 0, when segments are too
        // short for the offset).
        let sequences_from = |offset: usize| -> Vec<(usize, usize)> {
            let mut starts = Vec::new();
            for (s, (x, _)) in rows.iter().enumerate() {
                let len = train_len(x.len() / width);
                let mut first = offset;
                while first + steps <= len {
                    starts.push((s, first));
                    first += steps;
                }
            }
            starts
        };
        let mut starts = sequences_from(rng.gen_range(0..window));
        if starts.is_empty() {
            starts = sequences_from(0);
        }
        if starts.is_empty() {
            return Err(ModelError::NotEnoughData {
                windows: 0,
                steps,
                needed: 1,
            });
        }
        rand::seq::SliceRandom::shuffle(starts.as_mut_slice(), &mut rng);
        report.train_sequences = starts.len();
        let (mut epoch_loss, mut batches) = (0.0, 0);
        for batch in starts.chunks(config.batch_size) {
            let n = batch.len();
            let (mut h, mut c) = (
                Tensor::<2>::zeros([n, units], &device),
                Tensor::<2>::zeros([n, units], &device),
            );
            for w in 0..config.windows_per_sequence {
                let mut loss: Option<Tensor<1>> = None;
                for t in w * window..(w + 1) * window {
                    let (mut xt, mut yt) =
                        (Vec::with_capacity(n * width), Vec::with_capacity(n * d));
                    for &(s, first) in batch {
                        let (x, y) = &rows[s];
                        xt.extend_from_slice(&x[(first + t) * width..(first + t + 1) * width]);
                        yt.extend_from_slice(&y[(first + t) * d..(first + t + 1) * d]);
                    }
                    let xt = Tensor::<2>::from_data(TensorData::new(xt, [n, width]), &device);
                    let yt = Tensor::<2>::from_data(TensorData::new(yt, [n, d]), &device);
                    let prediction;
                    (prediction, h, c) = net.step(xt, h, c);
                    let step_loss = (prediction - yt).square().mean();
                    loss = Some(match loss {
                        Some(l) => l + step_loss,
                        None => step_loss,
                    });
                }
                let loss = loss
                    .expect("window of at least one step")
                    .div_scalar(window as f64);
                let value = scalar(&loss);
                if !value.is_finite() {
                    return Err(ModelError::Diverged(format!(
                        "loss became {value} in epoch {epoch}"
                    )));
                }
                let grads = GradientsParams::from_grads(loss.backward(), &net);
                net = optimizer.step(config.learning_rate, net, grads);
                // Truncation: the next window starts from this state, without its history.
                (h, c) = (h.detach(), c.detach());
                epoch_loss += value;
                batches += 1;
                report.gradient_steps += 1;
            }
        }
        report.epochs_run = epoch;
        let score = if has_validation {
            let trial = RecurrentModel {
                net: net.valid(),
                ..model.clone()
            };
            validation_error(&trial, replay, &train_len)
        } else {
            epoch_loss / batches as f64
        };
        if stopping.should_stop(epoch, score, || net.clone()) {
            break;
        }
    }
    model.net = stopping.into_best().valid();
    model.fits += 1;
    if has_validation {
        report.validation_mse = Some(validation_error(model, replay, &train_len));
    }
    report.wall_seconds = began.elapsed().as_secs_f64();
    Ok(report)
}

/// Mean one-step error over the held-out tail of every segment, hidden state carried from the start.
fn validation_error(
    model: &RecurrentModel,
    replay: &ReplayBuffer,
    train_len: &dyn Fn(usize) -> usize,
) -> f64 {
    let (mut sum, mut count) = (0.0, 0usize);
    for errors in model.episode_errors(replay) {
        let tail = &errors[train_len(errors.len())..];
        sum += tail.iter().sum::<f64>();
        count += tail.len();
    }
    sum / count.max(1) as f64
}

/// A matrix parameter's values, row-major.
fn param_values(t: &Param<Tensor<2>>) -> Vec<f32> {
    t.val()
        .to_data()
        .convert::<f32>()
        .try_to_vec::<f32>()
        .expect("float tensor")
}

#[inline]
fn sigmoid_f32(x: f32) -> f32 {
    1.0 / (1.0 + fast_exp(-x))
}

#[inline]
fn tanh_f32(x: f32) -> f32 {
    2.0 / (1.0 + fast_exp(-2.0 * x)) - 1.0
}

/// Rows per parallel task of [`FastRecurrent::step`].
const BLOCK_ROWS: usize = 64;

/// The trained cell and head in plain row-major arrays, with the input normalisation applied
/// per row and the target de-normalisation after the head.
#[derive(Debug, Clone)]
pub struct FastRecurrent {
    input_dim: usize,
    units: usize,
    /// [(in + H), 4H]: the input weights stacked on the hidden weights, so one product computes
    /// every gate.
    gate_weights: Vec<f32>,
    gate_bias: Vec<f32>,
    /// (input, output, weights [in][out], bias [out]).
    head: Vec<(usize, usize, Vec<f32>, Vec<f32>)>,
    input_norm: Normalizer,
    target_norm: Normalizer,
    layout: StateLayout,
    kept: Vec<usize>,
}

impl FastRecurrent {
    pub fn from_model(model: &RecurrentModel) -> Self {
        let mut gate_weights = param_values(&model.net.input_weight);
        gate_weights.extend(param_values(&model.net.hidden_weight));
        let head = model
            .net
            .head_weights
            .iter()
            .zip(&model.net.head_biases)
            .map(|(w, b)| {
                let dims = w.dims();
                (dims[0], dims[1], param_values(w), param_values(b))
            })
            .collect();
        Self {
            input_dim: model.layout.input_dim(false),
            units: model.config.hidden_units,
            gate_weights,
            gate_bias: param_values(&model.net.gate_bias),
            head,
            input_norm: model.input_norm.clone(),
            target_norm: model.target_norm.clone(),
            kept: model.layout.kept_inputs(),
            layout: model.layout.clone(),
        }
    }

    pub fn layout(&self) -> &StateLayout {
        &self.layout
    }

    /// Floats of recurrent state per row: h then c.
    pub fn latent_dim(&self) -> usize {
        2 * self.units
    }

    /// Floating-point operations per row and step.
    pub fn flops_per_row(&self) -> f64 {
        let gates = 2.0 * ((self.input_dim + self.units) * 4 * self.units) as f64;
        gates
            + self
                .head
                .iter()
                .map(|(i, o, _, _)| 2.0 * (i * o) as f64)
                .sum::<f64>()
    }

    /// Advances `rows` rows one step: reads (state, action) with the recurrent state `latent`,
    /// writes the predicted next state and the new recurrent state.
    pub fn step(
        &self,
        states: &[f32],
        latent: &[f32],
        actions: &[f32],
        rows: usize,
        next: &mut [f32],
        next_latent: &mut [f32],
    ) -> Result<(), ModelError> {
        let (s, a, l) = (
            self.layout.state_dim,
            self.layout.action_dim,
            self.latent_dim(),
        );
        for (what, got, expected) in [
            ("states", states.len(), rows * s),
            ("actions", actions.len(), rows * a),
            ("recurrent states", latent.len(), rows * l),
            ("next states", next.len(), rows * s),
            ("next recurrent states", next_latent.len(), rows * l),
        ] {
            if got != expected {
                return Err(ModelError::Dimension {
                    what,
                    got,
                    expected,
                });
            }
        }
        next.par_chunks_mut(BLOCK_ROWS * s)
            .zip(next_latent.par_chunks_mut(BLOCK_ROWS * l))
            .enumerate()
            .for_each(|(block, (next, next_latent))| {
                let first = block * BLOCK_ROWS;
                let count = next.len() / s;
                self.step_block(
                    &states[first * s..(first + count) * s],
                    &latent[first * l..(first + count) * l],
                    &actions[first * a..(first + count) * a],
                    count,
                    next,
                    next_latent,
                );
            });
        Ok(())
    }

    fn step_block(
        &self,
        states: &[f32],
        latent: &[f32],
        actions: &[f32],
        rows: usize,
        next: &mut [f32],
        next_latent: &mut [f32],
    ) {
        thread_local! {
            // Per-thread buffers reused across calls: fresh ones this size would be mapped and
            // faulted in by the allocator on every call.
            static SCRATCH: std::cell::RefCell<[Vec<f32>; 4]> = const { std::cell::RefCell::new([Vec::new(), Vec::new(), Vec::new(), Vec::new()]) };
        }
        SCRATCH.with(|scratch| {
            let [cell_input, gates, activations, out] = &mut *scratch.borrow_mut();
            self.step_block_with(
                states,
                latent,
                actions,
                rows,
                next,
                next_latent,
                cell_input,
                gates,
                activations,
                out,
            );
        });
    }

    #[allow(clippy::too_many_arguments)]
    fn step_block_with(
        &self,
        states: &[f32],
        latent: &[f32],
        actions: &[f32],
        rows: usize,
        next: &mut [f32],
        next_latent: &mut [f32],
        cell_input: &mut Vec<f32>,
        gates: &mut Vec<f32>,
        activations: &mut Vec<f32>,
        out: &mut Vec<f32>,
    ) {
        let (s, a, h, width) = (
            self.layout.state_dim,
            self.layout.action_dim,
            self.units,
            self.input_dim,
        );
        let cell_in = width + h;
        // [x | h] per row: the cell's input; [h' | x] per row: the head's.
        cell_input.resize(rows * cell_in, 0.0);
        for r in 0..rows {
            let row = &mut cell_input[r * cell_in..(r + 1) * cell_in];
            self.layout.write_input(
                &self.kept,
                &states[r * s..(r + 1) * s],
                None,
                &actions[r * a..(r + 1) * a],
                &mut row[..width],
            );
            for ((v, m), sd) in row[..width]
                .iter_mut()
                .zip(&self.input_norm.mean)
                .zip(&self.input_norm.std)
            {
                *v = (*v - m) / sd;
            }
            row[width..].copy_from_slice(&latent[r * 2 * h..r * 2 * h + h]);
        }
        gates.resize(rows * 4 * h, 0.0);
        matmul(rows, 4 * h, cell_in, cell_input, &self.gate_weights, gates);
        activations.resize(rows * (h + width), 0.0);
        for r in 0..rows {
            let g = &mut gates[r * 4 * h..(r + 1) * 4 * h];
            g.iter_mut().zip(&self.gate_bias).for_each(|(v, b)| *v += b);
            // Branch-free fast_exp forms, so that these loops vectorise.
            g[..2 * h].iter_mut().for_each(|v| *v = sigmoid_f32(*v));
            g[2 * h..3 * h].iter_mut().for_each(|v| *v = tanh_f32(*v));
            g[3 * h..].iter_mut().for_each(|v| *v = sigmoid_f32(*v));
            let c_old = &latent[r * 2 * h + h..(r + 1) * 2 * h];
            let (h_new, c_new) = next_latent[r * 2 * h..(r + 1) * 2 * h].split_at_mut(h);
            for j in 0..h {
                c_new[j] = g[h + j] * c_old[j] + g[j] * g[2 * h + j];
            }
            for j in 0..h {
                h_new[j] = g[3 * h + j] * tanh_f32(c_new[j]);
            }
            let head_row = &mut activations[r * (h + width)..(r + 1) * (h + width)];
            head_row[..h].copy_from_slice(h_new);
            head_row[h..].copy_from_slice(&cell_input[r * cell_in..r * cell_in + width]);
        }
        let last = self.head.len() - 1;
        for (k, (fan_in, fan_out, w, b)) in self.head.iter().enumerate() {
            out.resize(rows * fan_out, 0.0);
            matmul(
                rows,
                *fan_out,
                *fan_in,
                &activations[..rows * fan_in],
                w,
                out,
            );
            if k < last {
                bias_swish(out, b);
            } else {
                for row in out.chunks_exact_mut(*fan_out) {
                    row.iter_mut().zip(b).for_each(|(v, bias)| *v += bias);
                }
            }
            std::mem::swap(activations, out);
        }
        for r in 0..rows {
            let (state, next_state) = (&states[r * s..(r + 1) * s], &mut next[r * s..(r + 1) * s]);
            for j in 0..s {
                next_state[j] = state[j]
                    + activations[r * s + j] * self.target_norm.std[j]
                    + self.target_norm.mean[j];
            }
            self.layout.renormalise(next_state);
        }
    }
}
