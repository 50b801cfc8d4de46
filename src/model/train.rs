//! Training: Gaussian NLL (Eq. 1) with future-trajectory enhancement (Eq. 2), bootstrap members,
//! Adam, per-layer weight decay, log-variance bound penalty, validation split and early stopping.
//!
//! A training sample is a window of M consecutive recorded transitions. From the window's first
//! recorded state the model rolls forward M steps on its own predicted means with the recorded
//! actions; the loss averages, over the M steps, the NLL of each recorded next state given the
//! model's predicted state before it. Gradients flow through the whole rollout. M = 1 is the
//! ordinary one-step loss. Like PETS, the objective is mean-over-batch-and-dimensions, summed over
//! members, of `(target - mean)^2 / var + log var` in normalised target units.
//!
//! Each step's loss and gradients come from [`backprop`] (written out by hand over gemm, ~3x
//! faster than autodiff here) unless [`GradientPath::Burn`] asks for burn's autodiff, which the
//! tests use as the reference for the first.

use std::time::Instant;

use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::prelude::*;
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::backprop::{self, LossConstants, PlainAdam, PlainBatch};
use super::config::ModelConfig;
use super::dynamics::{cpu_device, DynamicsModel};
use super::ensemble::EnsembleNet;
use super::error::ModelError;
use super::fast::PlainNet;
use super::layout::StateLayout;
use super::normalizer::Normalizer;
use super::replay::{ReplayBuffer, WindowStart};

/// Transitions per validation chunk: the split holds out whole chunks, and windows never straddle
/// two chunks, so no validation transition is ever part of a training window.
const CHUNK_STEPS: usize = 50;
/// Windows per validation forward pass.
const EVAL_BATCH: usize = 1024;

/// Which parameters a fine-tune may change.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Trainable {
    /// Every weight, bias and log-variance bound (the default).
    #[default]
    All,
    /// Only the first layer's weights from the damage inputs: under one damage the damage vector
    /// is a constant, so this learns a per-unit shift of the first layer for that damage and
    /// nothing else (8 x 200 weights per member of the shipped ensemble's ~99,000), leaving what
    /// the weights encode about states and actions as it was.
    DamageInputs,
}

/// How a fine-tune is held to the model it starts from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FineTuneOptions {
    pub trainable: Trainable,
    /// Strength of the L2 pull towards the starting weights, `anchor ||theta - theta_0||^2 / 2`
    /// added to the loss (L2-SP, Li et al. 2018); 0 (default) adds none.
    pub anchor: f64,
}

impl FineTuneOptions {
    pub fn validate(&self) -> Result<(), String> {
        if !(self.anchor.is_finite() && self.anchor >= 0.0) {
            return Err(format!(
                "`anchor` must be a finite number >= 0, not {}",
                self.anchor
            ));
        }
        Ok(())
    }
}

/// What one `fit` did.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainReport {
    pub epochs_run: usize,
    /// Epoch (1-based) whose weights were kept.
    pub best_epoch: usize,
    /// Training objective per epoch (mean over batches).
    pub train_loss: Vec<f64>,
    /// Validation M-step objective per epoch (mean over members); empty without validation data.
    pub validation_loss: Vec<f64>,
    /// One-step Gaussian NLL per target dimension on the validation data with the kept weights
    /// (mean over members; for the deterministic model, with unit variance).
    pub validation_nll: Option<f64>,
    /// One-step mean squared error of the mean prediction in normalised target units.
    pub validation_mse: Option<f64>,
    pub train_windows: usize,
    pub validation_windows: usize,
    pub gradient_steps: usize,
    pub wall_seconds: f64,
}

/// Keeps the weights of the best-scoring epoch and says when `patience` epochs in a row (0: never)
/// brought no improvement.
pub(crate) struct EarlyStopping<T> {
    best: Option<(f64, T)>,
    best_epoch: usize,
    since_best: usize,
    patience: usize,
}

impl<T> EarlyStopping<T> {
    pub(crate) fn new(patience: usize) -> Self {
        Self {
            best: None,
            best_epoch: 0,
            since_best: 0,
            patience,
        }
    }

    /// Records an epoch's score (lower is better); `weights` is called only for a new best.
    /// Returns true when training should stop.
    pub(crate) fn should_stop(
        &mut self,
        epoch: usize,
        score: f64,
        weights: impl FnOnce() -> T,
    ) -> bool {
        if self.best.as_ref().is_none_or(|(b, _)| score < *b) {
            self.best = Some((score, weights()));
            self.best_epoch = epoch;
            self.since_best = 0;
            false
        } else {
            self.since_best += 1;
            self.patience > 0 && self.since_best >= self.patience
        }
    }

    pub(crate) fn best_epoch(&self) -> usize {
        self.best_epoch
    }

    /// The best epoch's weights (at least one epoch must have been recorded).
    pub(crate) fn into_best(self) -> T {
        self.best.expect("at least one epoch ran").1
    }
}

/// Constants of the loss, as tensors on the training device.
struct LossContext {
    kept: Tensor<1, Int>,
    input_mean: Tensor<3>,
    input_std: Tensor<3>,
    target_mean: Tensor<3>,
    target_std: Tensor<3>,
    quaternion: Option<usize>,
    state_dim: usize,
}

/// A batch of windows as tensors: states[i] and actions[i] are [B, N, .] for step i.
struct WindowBatch {
    states: Vec<Tensor<3>>,
    actions: Vec<Tensor<3>>,
    context: Option<Tensor<3>>,
}

impl LossContext {
    fn new(
        layout: &StateLayout,
        input_norm: &Normalizer,
        target_norm: &Normalizer,
        device: &Device,
    ) -> Self {
        let row = |v: &[f32]| {
            Tensor::<3>::from_data(TensorData::new(v.to_vec(), [1, 1, v.len()]), device)
        };
        let kept: Vec<i64> = layout.kept_inputs().iter().map(|&i| i as i64).collect();
        let n = kept.len();
        Self {
            kept: Tensor::<1, Int>::from_data(TensorData::new(kept, [n]), device),
            input_mean: row(&input_norm.mean),
            input_std: row(&input_norm.std),
            target_mean: row(&target_norm.mean),
            target_std: row(&target_norm.std),
            quaternion: layout.quaternion,
            state_dim: layout.state_dim,
        }
    }

    fn renormalise(&self, state: Tensor<3>) -> Tensor<3> {
        let Some(q) = self.quaternion else {
            return state;
        };
        let quat = state.clone().narrow(2, q, 4);
        let norm = quat.clone().square().sum_dim(2).sqrt() + 1e-8;
        let mut parts = Vec::new();
        if q > 0 {
            parts.push(state.clone().narrow(2, 0, q));
        }
        parts.push(quat / norm);
        if q + 4 < self.state_dim {
            parts.push(state.narrow(2, q + 4, self.state_dim - q - 4));
        }
        Tensor::cat(parts, 2)
    }

    /// Mean over steps of per-step (mean over rows and dims, summed over members) loss; returns the
    /// total and, for reporting, the first step's squared error and log-variance terms.
    fn rollout_loss(
        &self,
        net: &EnsembleNet,
        batch: &WindowBatch,
    ) -> (Tensor<1>, Tensor<1>, Option<Tensor<1>>) {
        let members = net.members() as f64;
        let steps = batch.actions.len();
        let mut predicted = batch.states[0].clone();
        let mut total: Option<Tensor<1>> = None;
        let mut first_sq = None;
        let mut first_lv = None;
        for i in 0..steps {
            let mut features = vec![predicted.clone().select(2, self.kept.clone())];
            if let Some(context) = &batch.context {
                features.push(context.clone());
            }
            features.push(batch.actions[i].clone());
            let x = (Tensor::cat(features, 2) - self.input_mean.clone()) / self.input_std.clone();
            let (mean, logvar) = net.forward(x);
            let target =
                (batch.states[i + 1].clone() - predicted.clone() - self.target_mean.clone())
                    / self.target_std.clone();
            let squared = (target - mean.clone()).square();
            let step_loss = match &logvar {
                Some(lv) => (squared.clone() * lv.clone().neg().exp() + lv.clone()).mean(),
                None => squared.clone().mean(),
            }
            .mul_scalar(members);
            if i == 0 {
                first_sq = Some(squared.mean());
                first_lv = logvar.map(|lv| lv.mean());
            }
            total = Some(match total {
                Some(t) => t + step_loss,
                None => step_loss,
            });
            predicted = self
                .renormalise(predicted + mean * self.target_std.clone() + self.target_mean.clone());
        }
        let total = total.expect("at least one step").div_scalar(steps as f64);
        (total, first_sq.expect("at least one step"), first_lv)
    }
}

/// Gathers windows into tensors. `picks[b]` lists the windows member b trains on in this batch.
/// The windows are read once, by [`gather_plain`]; this only regroups them by step.
fn gather(
    replay: &ReplayBuffer,
    picks: &[&[WindowStart]],
    steps: usize,
    use_context: bool,
    device: &Device,
) -> WindowBatch {
    let plain = gather_plain(replay, picks, steps, use_context);
    let (b, n) = (plain.members, plain.rows);
    let (s, a, c) = (replay.state_dim, replay.action_dim, replay.context_dim);
    // `values` is [B][count][N][width]; step i of it as a [B, N, width] tensor.
    let step_of = |values: &[f32], count: usize, width: usize, i: usize| {
        let data: Vec<f32> = (0..b)
            .flat_map(|m| {
                let at = (m * count + i) * n * width;
                values[at..at + n * width].iter().copied()
            })
            .collect();
        Tensor::<3>::from_data(TensorData::new(data, [b, n, width]), device)
    };
    WindowBatch {
        states: (0..=steps)
            .map(|i| step_of(&plain.states, steps + 1, s, i))
            .collect(),
        actions: (0..steps)
            .map(|i| step_of(&plain.actions, steps, a, i))
            .collect(),
        context: use_context
            .then(|| Tensor::<3>::from_data(TensorData::new(plain.contexts, [b, n, c]), device)),
    }
}

/// Normalisers over every recorded transition: inputs (kept state, damage if used, action) and
/// one-step state changes.
fn fit_normalizers(model: &DynamicsModel, replay: &ReplayBuffer) -> (Normalizer, Normalizer) {
    fit_input_target_normalizers(&model.layout, model.config.use_damage, replay)
}

/// Normalisers over every recorded transition for a model of `layout` that sees the context or
/// not: inputs (kept state, damage if used, action) and one-step state changes.
pub(crate) fn fit_input_target_normalizers(
    layout: &StateLayout,
    use_context: bool,
    replay: &ReplayBuffer,
) -> (Normalizer, Normalizer) {
    let kept = layout.kept_inputs();
    let width = layout.input_dim(use_context);
    let mut inputs = Vec::with_capacity(replay.len() * width);
    let mut deltas = Vec::with_capacity(replay.len() * layout.state_dim);
    let mut row = vec![0.0; width];
    for (index, segment) in replay.segments().iter().enumerate() {
        for step in 0..segment.len(replay.action_dim) {
            let state = replay.state(index, step);
            let next = replay.state(index, step + 1);
            let context = use_context.then(|| replay.context(index));
            layout.write_input(&kept, state, context, replay.action(index, step), &mut row);
            inputs.extend_from_slice(&row);
            deltas.extend(next.iter().zip(state).map(|(n, s)| n - s));
        }
    }
    (
        Normalizer::fit(&inputs, width),
        Normalizer::fit(&deltas, layout.state_dim),
    )
}

/// Appends the normalised model inputs (to `out.0`) and targets (to `out.1`) of the transitions
/// `steps` of a segment, for a model without the context (GrBAL, ReBAL).
pub(crate) fn normalised_rows(
    layout: &StateLayout,
    norms: (&Normalizer, &Normalizer),
    replay: &ReplayBuffer,
    segment: usize,
    steps: std::ops::Range<usize>,
    out: &mut (Vec<f32>, Vec<f32>),
) {
    let kept = layout.kept_inputs();
    let mut row = vec![0.0; layout.input_dim(false)];
    let (x, y) = out;
    for i in steps {
        let (state, next) = (replay.state(segment, i), replay.state(segment, i + 1));
        layout.write_input(&kept, state, None, replay.action(segment, i), &mut row);
        x.extend(
            row.iter()
                .zip(&norms.0.mean)
                .zip(&norms.0.std)
                .map(|((v, m), s)| (v - m) / s),
        );
        y.extend(
            (0..layout.state_dim).map(|j| (next[j] - state[j] - norms.1.mean[j]) / norms.1.std[j]),
        );
    }
}

/// Splits M-step windows into training and validation by whole chunks of `CHUNK_STEPS`.
pub(crate) fn split_windows(
    windows: Vec<WindowStart>,
    steps: usize,
    fraction: f64,
    rng: &mut ChaCha8Rng,
) -> (Vec<WindowStart>, Vec<WindowStart>) {
    let chunk_of = |w: &WindowStart| (w.segment, w.step / CHUNK_STEPS);
    let mut chunks: Vec<(usize, usize)> = windows.iter().map(chunk_of).collect();
    chunks.dedup();
    let validation_chunks = ((chunks.len() as f64) * fraction).round() as usize;
    if fraction <= 0.0 || chunks.len() < 2 || validation_chunks == 0 {
        return (windows, Vec::new());
    }
    chunks.shuffle(rng);
    let held_out: std::collections::HashSet<_> = chunks[..validation_chunks.min(chunks.len() - 1)]
        .iter()
        .copied()
        .collect();
    let mut train = Vec::new();
    let mut validation = Vec::new();
    for w in windows {
        let first = chunk_of(&w);
        let last = (w.segment, (w.step + steps - 1) / CHUNK_STEPS);
        if first != last {
            continue;
        }
        if held_out.contains(&first) {
            validation.push(w);
        } else {
            train.push(w);
        }
    }
    (train, validation)
}

/// Validation objective (mean over members) of `net` over `windows`, each member seeing every window.
fn evaluate(
    net: &EnsembleNet,
    ctx: &LossContext,
    replay: &ReplayBuffer,
    windows: &[WindowStart],
    steps: usize,
    use_context: bool,
) -> (f64, f64, Option<f64>) {
    let device = cpu_device();
    let members = net.members();
    let (mut loss_sum, mut sq_sum, mut lv_sum, mut count) = (0.0, 0.0, 0.0, 0.0);
    for chunk in windows.chunks(EVAL_BATCH) {
        let picks: Vec<&[WindowStart]> = (0..members).map(|_| chunk).collect();
        let batch = gather(replay, &picks, steps, use_context, &device);
        let (loss, sq, lv) = ctx.rollout_loss(net, &batch);
        let weight = chunk.len() as f64;
        loss_sum += scalar(&loss) / members as f64 * weight;
        sq_sum += scalar(&sq) * weight;
        if let Some(lv) = lv {
            lv_sum += scalar(&lv) * weight;
        }
        count += weight;
    }
    let lv_mean = net.probabilistic().then_some(lv_sum / count);
    (loss_sum / count, sq_sum / count, lv_mean)
}

pub(crate) fn scalar(t: &Tensor<1>) -> f64 {
    t.to_data()
        .convert::<f64>()
        .try_to_vec::<f64>()
        .expect("float scalar")[0]
}

/// Which code computes a training step: the hand-written gradients over gemm ([`backprop`], the
/// default) or burn's autodiff (the reference the tests hold the first to).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GradientPath {
    Plain,
    Burn,
}

impl GradientPath {
    pub fn name(self) -> &'static str {
        match self {
            GradientPath::Plain => "plain",
            GradientPath::Burn => "burn",
        }
    }
}

/// A network being trained, with its optimiser, on one of the two gradient paths. (One per fit,
/// moved once per step: the variants' size difference costs nothing worth a box.)
#[allow(clippy::large_enum_variant)]
enum Trainer {
    Burn {
        net: EnsembleNet,
        optimizer: ModuleOptimizer,
        ctx: LossContext,
        device: Device,
    },
    Plain {
        net: PlainNet,
        adam: PlainAdam,
        constants: LossConstants,
        hold: Option<Hold>,
    },
}

/// A fine-tune's constraints on the plain path, from [`FineTuneOptions`].
struct Hold {
    /// The weights the fine-tune started from, and the pull towards them (0: none).
    start: PlainNet,
    anchor: f32,
    /// 1 where a parameter may change, 0 where it stays; `None`: all may.
    trainable: Option<PlainNet>,
}

impl Hold {
    fn new(model: &DynamicsModel, options: &FineTuneOptions) -> Result<Option<Self>, ModelError> {
        options.validate().map_err(ModelError::Config)?;
        if *options == FineTuneOptions::default() {
            return Ok(None);
        }
        let start = PlainNet::of(&model.net);
        let trainable = match options.trainable {
            Trainable::All => None,
            Trainable::DamageInputs => {
                if !model.config.use_damage {
                    return Err(ModelError::Config(
                        "`trainable = \"damage_inputs\"` needs a model that sees the damage \
                         (`use_damage = true`)"
                            .into(),
                    ));
                }
                // The input is laid out as kept state numbers, then the damage, then the action.
                let first = model.layout.kept_inputs().len();
                let rows = first..first + model.layout.context_dim;
                Some(backprop::first_layer_rows_mask(&start, rows))
            }
        };
        Ok(Some(Self {
            start,
            anchor: options.anchor as f32,
            trainable,
        }))
    }

    fn apply(&self, net: &PlainNet, grads: &mut PlainNet) {
        if self.anchor > 0.0 {
            backprop::add_anchor(net, grads, &self.start, self.anchor);
        }
        if let Some(mask) = &self.trainable {
            backprop::mask_gradients(grads, mask);
        }
    }
}

/// A batch gathered for one of the paths.
#[allow(clippy::large_enum_variant)]
enum GatheredBatch {
    Burn(WindowBatch),
    Plain(PlainBatch),
}

impl Trainer {
    fn new(
        path: GradientPath,
        model: &DynamicsModel,
        input_norm: &Normalizer,
        target_norm: &Normalizer,
        hold: Option<Hold>,
    ) -> Self {
        match path {
            GradientPath::Burn => {
                // Only `fine_tune_with` holds a fit, and it always takes the plain path.
                assert!(hold.is_none(), "a held fine-tune runs on the plain path");
                let device = cpu_device().autodiff();
                Trainer::Burn {
                    ctx: LossContext::new(&model.layout, input_norm, target_norm, &device),
                    net: model.net.clone().to_device(&device).train(),
                    optimizer: AdamConfig::new().init(),
                    device,
                }
            }
            GradientPath::Plain => {
                let net = PlainNet::of(&model.net);
                Trainer::Plain {
                    adam: PlainAdam::new(&net),
                    net,
                    constants: LossConstants::new(
                        &model.layout,
                        model.config.use_damage,
                        input_norm,
                        target_norm,
                    ),
                    hold,
                }
            }
        }
    }

    fn gather(
        &self,
        replay: &ReplayBuffer,
        picks: &[&[WindowStart]],
        config: &ModelConfig,
    ) -> GatheredBatch {
        match self {
            Trainer::Burn { device, .. } => GatheredBatch::Burn(gather(
                replay,
                picks,
                config.future_steps,
                config.use_damage,
                device,
            )),
            Trainer::Plain { .. } => GatheredBatch::Plain(gather_plain(
                replay,
                picks,
                config.future_steps,
                config.use_damage,
            )),
        }
    }

    /// One gradient step on the windows `picks[b]` for each member b; returns the batch's fit
    /// loss (before weight decay and bound penalty).
    fn step(self, config: &ModelConfig, batch: &GatheredBatch) -> (Self, f64) {
        match (self, batch) {
            (
                Trainer::Burn {
                    net,
                    mut optimizer,
                    ctx,
                    device,
                },
                GatheredBatch::Burn(batch),
            ) => {
                let (fit_loss, _, _) = ctx.rollout_loss(&net, batch);
                let mut loss = fit_loss.clone() + net.weight_decay_loss(&config.weight_decay);
                if let Some(spread) = net.logvar_bound_spread() {
                    loss = loss + spread.mul_scalar(config.logvar_bound_penalty);
                }
                let value = scalar(&fit_loss);
                let grads = GradientsParams::from_grads(loss.backward(), &net);
                let net = optimizer.step(config.learning_rate, net, grads);
                (
                    Trainer::Burn {
                        net,
                        optimizer,
                        ctx,
                        device,
                    },
                    value,
                )
            }
            (
                Trainer::Plain {
                    mut net,
                    mut adam,
                    constants,
                    hold,
                },
                GatheredBatch::Plain(batch),
            ) => {
                let (value, mut grads) = backprop::loss_and_gradients(&net, &constants, batch);
                backprop::add_regularisers(
                    &net,
                    &mut grads,
                    &config.weight_decay,
                    config.logvar_bound_penalty,
                );
                if let Some(hold) = &hold {
                    hold.apply(&net, &mut grads);
                }
                adam.step(config.learning_rate, &mut net, &grads);
                (
                    Trainer::Plain {
                        net,
                        adam,
                        constants,
                        hold,
                    },
                    value,
                )
            }
            _ => unreachable!("a batch is gathered by the trainer that steps on it"),
        }
    }

    /// The current weights as an inference network.
    fn snapshot(&self) -> EnsembleNet {
        match self {
            Trainer::Burn { net, .. } => net.valid(),
            Trainer::Plain { net, .. } => net.to_net(&cpu_device()),
        }
    }
}

/// Gathers windows into plain arrays for [`backprop`]. `picks[b]` lists member b's windows.
pub(crate) fn gather_plain(
    replay: &ReplayBuffer,
    picks: &[&[WindowStart]],
    steps: usize,
    use_context: bool,
) -> PlainBatch {
    let (members, rows) = (picks.len(), picks[0].len());
    let (s, a, c) = (replay.state_dim, replay.action_dim, replay.context_dim);
    let mut batch = PlainBatch {
        members,
        rows,
        steps,
        states: Vec::with_capacity(members * (steps + 1) * rows * s),
        actions: Vec::with_capacity(members * steps * rows * a),
        contexts: Vec::with_capacity(if use_context { members * rows * c } else { 0 }),
    };
    for member in picks {
        for i in 0..=steps {
            for w in member.iter() {
                batch
                    .states
                    .extend_from_slice(replay.state(w.segment, w.step + i));
            }
        }
        for i in 0..steps {
            for w in member.iter() {
                batch
                    .actions
                    .extend_from_slice(replay.action(w.segment, w.step + i));
            }
        }
        if use_context {
            for w in member.iter() {
                batch.contexts.extend_from_slice(replay.context(w.segment));
            }
        }
    }
    batch
}

/// Training speed for `hobble bench model`, at the model's batch size and M.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StepRate {
    /// Gradient steps/s as in `fit`: gathering the batch from the replay buffer included.
    pub steps_per_s: f64,
    /// Gradient steps/s on batches gathered beforehand (the step alone, as PyTorch peers time it).
    pub raw_steps_per_s: f64,
}

/// Gradient steps per second on `path` (for `hobble bench model`): batches are gathered and
/// stepped exactly as in `fit`, and separately stepped on batches gathered in advance.
pub fn gradient_step_rate(
    model: &DynamicsModel,
    replay: &ReplayBuffer,
    steps: usize,
    path: GradientPath,
) -> Result<StepRate, ModelError> {
    let config = model.config.clone();
    let windows = replay.windows(config.future_steps);
    if windows.len() < config.batch_size {
        return Err(ModelError::NotEnoughData {
            windows: windows.len(),
            steps: config.future_steps,
            needed: config.batch_size,
        });
    }
    let steps = steps.max(1);
    let (input_norm, target_norm) = fit_normalizers(model, replay);
    let mut trainer = Trainer::new(path, model, &input_norm, &target_norm, None);
    let picks_for = |k: usize| -> Vec<&[WindowStart]> {
        (0..config.members())
            .map(|b| {
                let start = ((k * config.members() + b) * config.batch_size)
                    % (windows.len() - config.batch_size + 1);
                &windows[start..start + config.batch_size]
            })
            .collect()
    };
    let warm_up = trainer.gather(replay, &picks_for(0), &config);
    (trainer, _) = trainer.step(&config, &warm_up);
    let began = Instant::now();
    for k in 1..=steps {
        let batch = trainer.gather(replay, &picks_for(k), &config);
        (trainer, _) = trainer.step(&config, &batch);
    }
    let steps_per_s = steps as f64 / began.elapsed().as_secs_f64();
    let batches: Vec<GatheredBatch> = (1..=steps)
        .map(|k| trainer.gather(replay, &picks_for(k), &config))
        .collect();
    let began = Instant::now();
    for batch in &batches {
        (trainer, _) = trainer.step(&config, batch);
    }
    Ok(StepRate {
        steps_per_s,
        raw_steps_per_s: steps as f64 / began.elapsed().as_secs_f64(),
    })
}

/// Trains `model` on everything in `replay`, continuing from its current weights; refits the
/// normalisers first. Keeps the weights of the best validation epoch.
pub fn fit(model: &mut DynamicsModel, replay: &ReplayBuffer) -> Result<TrainReport, ModelError> {
    fit_with(model, replay, true, GradientPath::Plain, None)
}

/// [`fit`] on a chosen gradient path (the tests and benches compare the two).
pub fn fit_on(
    model: &mut DynamicsModel,
    replay: &ReplayBuffer,
    path: GradientPath,
) -> Result<TrainReport, ModelError> {
    fit_with(model, replay, true, path, None)
}

/// Like [`fit`], but keeps the model's normalisers: for fine-tuning a trained model on a little
/// new data (the model-server), where refitted statistics would shift every input the weights
/// were trained on.
pub fn fine_tune(
    model: &mut DynamicsModel,
    replay: &ReplayBuffer,
) -> Result<TrainReport, ModelError> {
    fine_tune_with(model, replay, &FineTuneOptions::default())
}

/// [`fine_tune`] with some parameters frozen and/or the weights pulled towards where they started.
pub fn fine_tune_with(
    model: &mut DynamicsModel,
    replay: &ReplayBuffer,
    options: &FineTuneOptions,
) -> Result<TrainReport, ModelError> {
    let hold = Hold::new(model, options)?;
    fit_with(model, replay, false, GradientPath::Plain, hold)
}

fn fit_with(
    model: &mut DynamicsModel,
    replay: &ReplayBuffer,
    refit_normalizers: bool,
    path: GradientPath,
    hold: Option<Hold>,
) -> Result<TrainReport, ModelError> {
    let began = Instant::now();
    let config = model.config.clone();
    let layout = model.layout.clone();
    if (replay.state_dim, replay.action_dim) != (layout.state_dim, layout.action_dim)
        || (config.use_damage && replay.context_dim != layout.context_dim)
    {
        return Err(ModelError::Dimension {
            what: "replay state/action/context",
            got: replay.state_dim,
            expected: layout.state_dim,
        });
    }
    let steps = config.future_steps;
    let mut rng =
        ChaCha8Rng::seed_from_u64(config.seed ^ (model.fits.wrapping_mul(0x9e37_79b9_7f4a_7c15)));
    let windows = replay.windows(steps);
    let (train, validation) = split_windows(windows, steps, config.validation_fraction, &mut rng);
    if train.len() < 2 {
        return Err(ModelError::NotEnoughData {
            windows: train.len(),
            steps,
            needed: 2,
        });
    }

    let (input_norm, target_norm) = if refit_normalizers {
        fit_normalizers(model, replay)
    } else {
        (model.input_norm.clone(), model.target_norm.clone())
    };
    let eval_ctx = LossContext::new(&layout, &input_norm, &target_norm, &cpu_device());

    let members = config.members();
    // Each member trains on its own bootstrap resample (with replacement); the vanilla model on the data itself.
    let bootstraps: Vec<Vec<WindowStart>> = (0..members)
        .map(|_| {
            if config.probabilistic() {
                (0..train.len())
                    .map(|_| train[rng.gen_range(0..train.len())])
                    .collect()
            } else {
                train.clone()
            }
        })
        .collect();

    let mut trainer = Trainer::new(path, model, &input_norm, &target_norm, hold);
    let mut report = TrainReport {
        epochs_run: 0,
        best_epoch: 0,
        train_loss: Vec::new(),
        validation_loss: Vec::new(),
        validation_nll: None,
        validation_mse: None,
        train_windows: train.len(),
        validation_windows: validation.len(),
        gradient_steps: 0,
        wall_seconds: 0.0,
    };
    let mut stopping = EarlyStopping::new(config.patience);
    let batch_size = config.batch_size.min(train.len());
    let mut orders = bootstraps;
    for epoch in 1..=config.epochs {
        for order in orders.iter_mut() {
            order.shuffle(&mut rng);
        }
        let (mut epoch_loss, mut batches) = (0.0, 0);
        for start in (0..train.len()).step_by(batch_size) {
            let end = (start + batch_size).min(train.len());
            let picks: Vec<&[WindowStart]> = orders.iter().map(|o| &o[start..end]).collect();
            let batch = trainer.gather(replay, &picks, &config);
            let value;
            (trainer, value) = trainer.step(&config, &batch);
            if !value.is_finite() {
                return Err(ModelError::Diverged(format!(
                    "loss became {value} in epoch {epoch}"
                )));
            }
            epoch_loss += value;
            batches += 1;
            report.gradient_steps += 1;
        }
        report.epochs_run = epoch;
        report.train_loss.push(epoch_loss / batches as f64);
        // This epoch's weights, to validate and, if best, to keep.
        let weights = trainer.snapshot();
        let score = if validation.is_empty() {
            epoch_loss / batches as f64
        } else {
            let (loss, _, _) = evaluate(
                &weights,
                &eval_ctx,
                replay,
                &validation,
                steps,
                config.use_damage,
            );
            report.validation_loss.push(loss);
            loss
        };
        if stopping.should_stop(epoch, score, || weights) {
            break;
        }
    }
    report.best_epoch = stopping.best_epoch();
    model.net = stopping.into_best();
    model.input_norm = input_norm;
    model.target_norm = target_norm;
    model.fits += 1;
    if !validation.is_empty() {
        // One-step scores on the first transition of every validation window. For the Gaussian
        // model the objective is E[sq / var + log var] per dimension, so the NLL per dimension is
        // half of it plus 0.5 log 2 pi; for the deterministic model the variance is taken as 1.
        let (loss, mse, _) = evaluate(
            &model.net,
            &eval_ctx,
            replay,
            &validation,
            1,
            config.use_damage,
        );
        report.validation_mse = Some(mse);
        report.validation_nll = Some(0.5 * (loss + (2.0 * std::f64::consts::PI).ln()));
    }
    report.wall_seconds = began.elapsed().as_secs_f64();
    Ok(report)
}

/// burn's autodiff loss and gradients of one batch, as plain arrays: the reference that
/// [`backprop`]'s hand-written gradients are tested against.
#[cfg(test)]
pub(crate) fn burn_loss_and_gradients(
    model: &DynamicsModel,
    replay: &ReplayBuffer,
    picks: &[&[WindowStart]],
    input_norm: &Normalizer,
    target_norm: &Normalizer,
) -> (f64, PlainNet) {
    use super::ensemble::tensor_values;
    use super::fast::PlainLayer;
    let device = cpu_device().autodiff();
    let ctx = LossContext::new(&model.layout, input_norm, target_norm, &device);
    let net = model.net.clone().to_device(&device).train();
    let batch = gather(
        replay,
        picks,
        model.config.future_steps,
        model.config.use_damage,
        &device,
    );
    let (loss, _, _) = ctx.rollout_loss(&net, &batch);
    let value = scalar(&loss);
    let grads = loss.backward();
    let values = |p: &burn::module::Param<Tensor<3>>| {
        tensor_values(
            &p.val()
                .grad(&grads)
                .expect("every parameter has a gradient"),
        )
        .0
    };
    let layers = net
        .weights
        .iter()
        .zip(&net.biases)
        .map(|(w, b)| PlainLayer {
            input: w.dims()[1],
            output: w.dims()[2],
            weights: values(w),
            biases: values(b),
        })
        .collect();
    let bounds = match (&net.max_logvar, &net.min_logvar) {
        (Some(max), Some(min)) => Some((values(max), values(min))),
        _ => None,
    };
    (
        value,
        PlainNet {
            members: net.members(),
            layers,
            output_dim: net.output_dim,
            bounds,
        },
    )
}
