//! Behaviour of the whole model on synthetic systems whose dynamics we know exactly.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::*;

fn gauss(rng: &mut ChaCha8Rng) -> f32 {
    let v: f64 = StandardNormal.sample(rng);
    v as f32
}

/// A small, quick configuration for tests: same code paths as the paper's, fewer units and epochs.
fn small_config(
    members: usize,
    future_steps: usize,
    use_damage: bool,
    epochs: usize,
) -> ModelConfig {
    ModelConfig {
        ensemble_size: members,
        hidden: vec![64, 64],
        weight_decay: vec![2.5e-5, 5e-5, 1e-4],
        future_steps,
        use_damage,
        epochs,
        patience: 0,
        batch_size: 64,
        learning_rate: 3e-3,
        seed: 7,
        ..ModelConfig::default()
    }
}

/// Damped rotation with state-dependent noise: s' = A s + B a + sigma(s) * eps.
struct NoisyLinear;

impl NoisyLinear {
    const A: [[f32; 2]; 2] = [[0.9, 0.2], [-0.2, 0.9]];
    const B: [f32; 2] = [0.5, 0.3];

    fn mean(s: &[f32], a: f32) -> [f32; 2] {
        [
            Self::A[0][0] * s[0] + Self::A[0][1] * s[1] + Self::B[0] * a,
            Self::A[1][0] * s[0] + Self::A[1][1] * s[1] + Self::B[1] * a,
        ]
    }

    fn sigma(s: &[f32]) -> f32 {
        0.01 + 0.08 * s[0].abs()
    }

    fn record(episodes: usize, steps: usize, seed: u64) -> ReplayBuffer {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut replay = ReplayBuffer::new(2, 1, 0);
        for episode in 0..episodes {
            let mut s = [rng.gen_range(-1.0..1.0), rng.gen_range(-1.0..1.0)];
            for _ in 0..steps {
                let a: f32 = rng.gen_range(-1.0..1.0);
                let m = Self::mean(&s, a);
                let sd = Self::sigma(&s);
                let next = [m[0] + sd * gauss(&mut rng), m[1] + sd * gauss(&mut rng)];
                replay.push(episode as u64, &s, &[a], &next, &[]).unwrap();
                s = next;
            }
        }
        replay
    }
}

#[test]
fn fits_a_noisy_linear_system_to_its_noise_floor_and_learns_the_noise() {
    let replay = NoisyLinear::record(40, 100, 1);
    let mut model =
        DynamicsModel::new(small_config(3, 1, false, 40), StateLayout::plain(2, 1, 0)).unwrap();
    let report = fit(&mut model, &replay).unwrap();
    assert!(
        report.validation_windows > 0 && report.best_epoch > 0,
        "{report:?}"
    );

    // Fresh held-out data from the same system.
    let mut rng = ChaCha8Rng::seed_from_u64(99);
    let rows = 400;
    let members = model.members();
    let mut states = Vec::new();
    let mut actions = Vec::new();
    for _ in 0..rows {
        states.extend([rng.gen_range(-1.0f32..1.0), rng.gen_range(-1.0f32..1.0)]);
        actions.push(rng.gen_range(-1.0f32..1.0));
    }
    // Every member sees the same rows.
    let all_states: Vec<f32> = (0..members).flat_map(|_| states.iter().copied()).collect();
    let all_actions: Vec<f32> = (0..members).flat_map(|_| actions.iter().copied()).collect();
    let prediction = model.predict(&all_states, &[], &all_actions, rows).unwrap();
    let variance = prediction.variance.as_ref().unwrap();
    let (mut mean_error, mut noise, mut ratio_log) = (0.0f64, 0.0f64, Vec::new());
    for r in 0..rows {
        let s = &states[2 * r..2 * r + 2];
        let truth = NoisyLinear::mean(s, actions[r]);
        let true_var = NoisyLinear::sigma(s).powi(2) as f64;
        for j in 0..2 {
            let mut mean = 0.0;
            let mut var = 0.0;
            for m in 0..members {
                mean += prediction.mean_next[(m * rows + r) * 2 + j] as f64 / members as f64;
                var += variance[(m * rows + r) * 2 + j] as f64 / members as f64;
            }
            mean_error += (mean - truth[j] as f64).powi(2);
            noise += true_var;
            ratio_log.push((var / true_var).ln());
        }
    }
    let mean_log = ratio_log.iter().sum::<f64>() / ratio_log.len() as f64;
    eprintln!(
        "mean error {mean_error:.5} vs noise {noise:.5}; variance ratio (geometric mean) {:.3}",
        mean_log.exp()
    );
    // The mean is learnt well below the noise floor: its error is a small share of the noise.
    assert!(
        mean_error < 0.25 * noise,
        "mean error {mean_error} vs noise {noise}"
    );
    // The predicted variance tracks the true, state-dependent variance within a factor of 2
    // (geometric mean of the ratio), and on most rows within a factor of 3.
    assert!(
        mean_log.abs() < 2f64.ln(),
        "variance off by a factor {}",
        mean_log.exp()
    );
    let within3 =
        ratio_log.iter().filter(|l| l.abs() < 3f64.ln()).count() as f64 / ratio_log.len() as f64;
    assert!(
        within3 > 0.8,
        "only {within3} of rows have variance within 3x"
    );
}

/// A lightly damped pendulum-like oscillator, recorded through a noisy sensor: the recorded
/// states carry measurement noise, the dynamics none. A one-step fit regresses noisy next states
/// on noisy inputs and comes out biased (errors-in-variables), and that bias compounds over a
/// rollout; the M-step loss feeds the model its own predictions and is far less biased.
fn oscillator_replay(episodes: usize, steps: usize, seed: u64) -> ReplayBuffer {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut replay = ReplayBuffer::new(2, 1, 0);
    let sensor = 0.1;
    for episode in 0..episodes {
        let mut s = [rng.gen_range(-1.5f32..1.5), rng.gen_range(-1.5f32..1.5)];
        let mut seen = [
            s[0] + sensor * gauss(&mut rng),
            s[1] + sensor * gauss(&mut rng),
        ];
        for _ in 0..steps {
            let a: f32 = rng.gen_range(-1.0..1.0);
            s = oscillator_step(&s, a);
            let next_seen = [
                s[0] + sensor * gauss(&mut rng),
                s[1] + sensor * gauss(&mut rng),
            ];
            replay
                .push(episode as u64, &seen, &[a], &next_seen, &[])
                .unwrap();
            seen = next_seen;
        }
    }
    replay
}

fn oscillator_step(s: &[f32], a: f32) -> [f32; 2] {
    let dt = 0.1;
    let (x, v) = (s[0], s[1]);
    let acc = -x.sin() * 4.0 - 0.05 * v + a;
    let v2 = v + dt * acc;
    [x + dt * v2, v2]
}

/// Mean squared error of 10-step open-loop rollouts on the model's means from noise-free truth.
fn rollout_error(model: &DynamicsModel, horizon: usize, seed: u64) -> f64 {
    let fast = FastEnsemble::from_model(model);
    let members = fast.members();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut total = 0.0;
    let starts = 200;
    let mut truth: Vec<[f32; 2]> = (0..starts)
        .map(|_| [rng.gen_range(-1.5f32..1.5), rng.gen_range(-1.5f32..1.5)])
        .collect();
    let mut predicted: Vec<f32> = (0..members)
        .flat_map(|_| truth.iter().flat_map(|s| s.iter().copied()))
        .collect();
    for _ in 0..horizon {
        let actions: Vec<f32> = (0..starts).map(|_| rng.gen_range(-1.0f32..1.0)).collect();
        let all_actions: Vec<f32> = (0..members).flat_map(|_| actions.iter().copied()).collect();
        predicted = fast
            .predict(&predicted, &[], &all_actions, starts)
            .unwrap()
            .mean_next;
        for (s, a) in truth.iter_mut().zip(&actions) {
            *s = oscillator_step(s, *a);
        }
    }
    for m in 0..members {
        for (r, s) in truth.iter().enumerate() {
            for j in 0..2 {
                total += (predicted[(m * starts + r) * 2 + j] - s[j]).powi(2) as f64;
            }
        }
    }
    total / (members * starts * 2) as f64
}

#[test]
fn future_trajectory_training_lowers_multi_step_error() {
    let replay = oscillator_replay(12, 100, 3);
    let mut errors = Vec::new();
    for m in [1, 5, 10] {
        let mut model =
            DynamicsModel::new(small_config(2, m, false, 30), StateLayout::plain(2, 1, 0)).unwrap();
        fit(&mut model, &replay).unwrap();
        errors.push(rollout_error(&model, 10, 5));
    }
    eprintln!("10-step rollout MSE for M = 1, 5, 10: {errors:?}");
    assert!(
        errors[1] < 0.6 * errors[0],
        "M=5 rollout MSE {} not clearly below M=1's {}",
        errors[1],
        errors[0]
    );
    assert!(
        errors[2] < 0.6 * errors[0],
        "M=10 rollout MSE {} not clearly below M=1's {}",
        errors[2],
        errors[0]
    );
}

/// Two regimes that differ only in the hidden damage flag: the action pushes the state one way
/// when healthy and has no effect when damaged.
fn regimes_replay(seed: u64) -> ReplayBuffer {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut replay = ReplayBuffer::new(1, 1, 1);
    for episode in 0..40 {
        let healthy = episode % 2 == 0;
        let mut s = [rng.gen_range(-1.0f32..1.0)];
        for _ in 0..50 {
            let a: f32 = rng.gen_range(-1.0..1.0);
            let next = [0.8 * s[0] + if healthy { a } else { -a }];
            replay
                .push(episode, &s, &[a], &next, &[if healthy { 1.0 } else { 0.0 }])
                .unwrap();
            s = next;
        }
    }
    replay
}

#[test]
fn the_damage_vector_lets_one_model_fit_two_regimes() {
    let replay = regimes_replay(4);
    let mut mse = Vec::new();
    for use_damage in [true, false] {
        let mut model = DynamicsModel::new(
            small_config(2, 1, use_damage, 25),
            StateLayout::plain(1, 1, 1),
        )
        .unwrap();
        let report = fit(&mut model, &replay).unwrap();
        mse.push(report.validation_mse.unwrap());
    }
    eprintln!(
        "validation MSE with damage vector {:.5}, without {:.5}",
        mse[0], mse[1]
    );
    assert!(
        mse[0] < 0.05 * mse[1],
        "validation MSE with damage vector {} vs without {}",
        mse[0],
        mse[1]
    );
}

#[test]
fn save_load_is_bit_identical_and_fast_path_matches_burn() {
    let replay = NoisyLinear::record(6, 60, 2);
    let mut model =
        DynamicsModel::new(small_config(2, 2, false, 2), StateLayout::plain(2, 1, 0)).unwrap();
    fit(&mut model, &replay).unwrap();

    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    checkpoint::save(&model, &path).unwrap();
    let loaded = checkpoint::load(&path).unwrap();

    let rows = 50;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let states: Vec<f32> = (0..2 * rows * 2)
        .map(|_| rng.gen_range(-1.0..1.0))
        .collect();
    let actions: Vec<f32> = (0..2 * rows).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let a = model.predict(&states, &[], &actions, rows).unwrap();
    let b = loaded.predict(&states, &[], &actions, rows).unwrap();
    assert_eq!(a, b, "a reloaded model must predict bit for bit the same");
    let fast_a = FastEnsemble::from_model(&model)
        .predict(&states, &[], &actions, rows)
        .unwrap();
    let fast_b = FastEnsemble::from_model(&loaded)
        .predict(&states, &[], &actions, rows)
        .unwrap();
    assert_eq!(fast_a, fast_b);
    for (x, y) in a.mean_next.iter().zip(&fast_a.mean_next) {
        assert!(
            (x - y).abs() < 1e-4 * x.abs().max(1.0),
            "fast mean {y} vs burn {x}"
        );
    }
    for (x, y) in a
        .variance
        .unwrap()
        .iter()
        .zip(fast_a.variance.as_ref().unwrap())
    {
        assert!(
            (x - y).abs() < 1e-3 * x.abs().max(1e-6),
            "fast variance {y} vs burn {x}"
        );
    }
}

#[test]
fn fast_path_matches_burn_on_the_quadruped_shape() {
    // The paper's network on the quadruped's layout, untrained but with non-trivial normalisers.
    let config = ModelConfig {
        ensemble_size: 5,
        ..ModelConfig::default()
    };
    let mut model = DynamicsModel::new(config, crate::test_robots::quadruped_layout()).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let width = model.input_dim();
    model.input_norm = Normalizer {
        mean: (0..width).map(|_| rng.gen_range(-0.5..0.5)).collect(),
        std: (0..width).map(|_| rng.gen_range(0.5..2.0)).collect(),
    };
    model.target_norm = Normalizer {
        mean: (0..26).map(|_| rng.gen_range(-0.1..0.1)).collect(),
        std: (0..26).map(|_| rng.gen_range(0.01..1.0)).collect(),
    };
    let rows = 230; // not a multiple of the block size
    let total = 5 * rows;
    let mut states: Vec<f32> = (0..total * 26).map(|_| rng.gen_range(-1.0..1.0)).collect();
    for s in states.chunks_exact_mut(26) {
        model.layout.renormalise(s);
    }
    let contexts: Vec<f32> = (0..total * 8)
        .map(|_| if rng.gen_bool(0.8) { 1.0 } else { 0.0 })
        .collect();
    let actions: Vec<f32> = (0..total * 8).map(|_| rng.gen_range(-1.0..1.0)).collect();
    let reference = model.predict(&states, &contexts, &actions, rows).unwrap();
    let fast = FastEnsemble::from_model(&model)
        .predict(&states, &contexts, &actions, rows)
        .unwrap();
    let worst = reference
        .mean_next
        .iter()
        .zip(&fast.mean_next)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(worst < 1e-4, "largest mean difference {worst}");
    let worst_var = reference
        .variance
        .unwrap()
        .iter()
        .zip(fast.variance.unwrap())
        .map(|(a, b)| ((a - b) / a).abs())
        .fold(0.0f32, f32::max);
    assert!(
        worst_var < 1e-3,
        "largest relative variance difference {worst_var}"
    );
}

#[test]
fn bad_input_is_a_clear_error() {
    let model =
        DynamicsModel::new(small_config(2, 1, true, 1), StateLayout::plain(2, 1, 1)).unwrap();
    let err = model
        .predict(&[0.0; 3], &[1.0; 2], &[0.0; 2], 1)
        .unwrap_err();
    assert!(
        matches!(
            err,
            ModelError::Dimension {
                what: "states",
                got: 3,
                expected: 4
            }
        ),
        "{err}"
    );
    let err = model
        .predict(&[0.0, f32::NAN, 0.0, 0.0], &[1.0; 2], &[0.0; 2], 1)
        .unwrap_err();
    assert!(matches!(err, ModelError::NotFinite { .. }), "{err}");

    // Training data with NaN is refused at the door, naming the field.
    let mut replay = ReplayBuffer::new(2, 1, 1);
    let err = replay
        .push(0, &[0.0, 0.0], &[0.0], &[f32::NAN, 0.0], &[1.0])
        .unwrap_err();
    assert!(err.to_string().contains("next state"), "{err}");
    // Too little data is an error, not a panic.
    replay
        .push(0, &[0.0, 0.0], &[0.0], &[0.1, 0.0], &[1.0])
        .unwrap();
    let mut model = model;
    assert!(matches!(
        fit(&mut model, &replay),
        Err(ModelError::NotEnoughData { .. })
    ));
    // A replay of another shape is refused.
    let other = NoisyLinear::record(2, 10, 0);
    assert!(matches!(
        fit(&mut model, &other),
        Err(ModelError::Dimension { .. })
    ));

    // Invalid configs name the key.
    let bad = ModelConfig {
        weight_decay: vec![0.0],
        ..ModelConfig::default()
    };
    let err = DynamicsModel::new(bad, crate::test_robots::quadruped_layout()).unwrap_err();
    assert!(err.to_string().contains("weight_decay"), "{err}");
}

#[test]
fn mismatched_or_corrupt_checkpoints_are_clear_errors() {
    let model =
        DynamicsModel::new(small_config(2, 1, false, 1), StateLayout::plain(2, 1, 0)).unwrap();
    let bytes = checkpoint::to_bytes(&model).unwrap();
    // Claim a wider network than the tensors hold.
    let at = bytes
        .windows(7)
        .position(|w| w == b"[64,64]")
        .expect("the config is in the header");
    let mut tampered = bytes.clone();
    tampered[at + 5] = b'5';
    let err = checkpoint::from_bytes(&tampered).err().unwrap();
    assert!(err.to_string().contains("shape"), "{err}");
    let err = checkpoint::from_bytes(b"not a checkpoint at all")
        .err()
        .unwrap();
    assert!(err.to_string().contains("safetensors"), "{err}");
    let dir = tempfile::tempdir().unwrap();
    let err = checkpoint::load(&dir.path().join("missing.safetensors"))
        .err()
        .unwrap();
    assert!(err.to_string().contains("missing.safetensors"), "{err}");
}

#[test]
fn training_is_deterministic_for_a_seed() {
    let replay = NoisyLinear::record(5, 60, 6);
    let run = || {
        let mut model =
            DynamicsModel::new(small_config(2, 2, false, 2), StateLayout::plain(2, 1, 0)).unwrap();
        let report = fit(&mut model, &replay).unwrap();
        let weights: Vec<Vec<f32>> = model
            .net
            .weights
            .iter()
            .map(|w| ensemble::tensor_values(&w.val()).0)
            .collect();
        (weights, report.train_loss, model.target_norm)
    };
    let (a, loss_a, norm_a) = run();
    let (b, loss_b, norm_b) = run();
    assert_eq!(loss_a, loss_b);
    assert_eq!(norm_a, norm_b);
    assert!(a == b, "same seed must give identical weights");
}

#[test]
fn the_hand_written_gradient_path_follows_burns_loss_curve() {
    // Same seed, same batches, same Adam: the two gradient paths differ only in rounding (and the
    // plain path's polynomial exp, relative error < 1e-6), so whole training runs (8 epochs of
    // mini-batches, then early stopping's choice) must agree closely.
    let replay = NoisyLinear::record(8, 80, 11);
    for (kind, future_steps) in [
        (ModelKind::Pe, 1),
        (ModelKind::Pe, 3),
        (ModelKind::Vanilla, 2),
    ] {
        let run = |path| {
            let config = ModelConfig {
                kind,
                ..small_config(3, future_steps, false, 8)
            };
            let mut model = DynamicsModel::new(config, StateLayout::plain(2, 1, 0)).unwrap();
            train::fit_on(&mut model, &replay, path).unwrap()
        };
        let plain = run(train::GradientPath::Plain);
        let burn = run(train::GradientPath::Burn);
        let worst = plain
            .train_loss
            .iter()
            .chain(&plain.validation_loss)
            .zip(burn.train_loss.iter().chain(&burn.validation_loss))
            .map(|(a, b)| ((a - b) / b.abs().max(1e-3)).abs())
            .fold(0.0f64, f64::max);
        // Measured: 1.7e-6 at most (PE, M = 1).
        assert!(
            worst < 2e-5,
            "{kind:?} M = {future_steps}: loss curves differ by {worst:.2e} (plain {:?}, burn {:?})",
            plain.train_loss,
            burn.train_loss
        );
        assert_eq!(plain.best_epoch, burn.best_epoch);
        let (a, b) = (plain.validation_nll.unwrap(), burn.validation_nll.unwrap());
        assert!(
            (a - b).abs() < 2e-5 * b.abs().max(1.0),
            "validation NLL {a} against {b}"
        );
    }
}

/// Three damage regimes of a 1-D system with a 2-number damage vector: healthy `[1, 1]`
/// (s' = 0.8 s + a), `[0, 1]` (s' = 0.8 s - a) and the one a fine-tune must learn, `[1, 0]`
/// (s' = 0.8 s + 0.3 a + 0.4).
fn damage_regime_replay(damages: &[[f32; 2]], episodes: usize, seed: u64) -> ReplayBuffer {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut replay = ReplayBuffer::new(1, 1, 2);
    for episode in 0..episodes {
        let damage = damages[episode % damages.len()];
        let mut s = [rng.gen_range(-1.0f32..1.0)];
        for _ in 0..50 {
            let a: f32 = rng.gen_range(-1.0..1.0);
            let next = [match damage {
                [1.0, 1.0] => 0.8 * s[0] + a,
                [0.0, 1.0] => 0.8 * s[0] - a,
                _ => 0.8 * s[0] + 0.3 * a + 0.4,
            }];
            replay
                .push(episode as u64, &s, &[a], &next, &damage)
                .unwrap();
            s = next;
        }
    }
    replay
}

/// One-step error of the ensemble's mean prediction on every transition of `replay` (the
/// model-server's held-out measure, in the state's own units).
fn one_step_mse(model: &DynamicsModel, replay: &ReplayBuffer) -> f64 {
    evaluate::holdout_error(model, replay, &[1.0]).unwrap().mse
}

/// Euclidean distance between two networks' parameters (weights and biases).
fn weight_distance(a: &DynamicsModel, b: &DynamicsModel) -> f64 {
    let (a, b) = (fast::PlainNet::of(&a.net), fast::PlainNet::of(&b.net));
    a.layers
        .iter()
        .zip(&b.layers)
        .flat_map(|(x, y)| {
            x.weights
                .iter()
                .zip(&y.weights)
                .chain(x.biases.iter().zip(&y.biases))
        })
        .map(|(x, y)| f64::from(x - y).powi(2))
        .sum::<f64>()
        .sqrt()
}

/// A model trained on the two known regimes, for the fine-tunes below.
fn two_regime_model() -> DynamicsModel {
    let mut model =
        DynamicsModel::new(small_config(2, 1, true, 25), StateLayout::plain(1, 1, 2)).unwrap();
    fit(
        &mut model,
        &damage_regime_replay(&[[1.0, 1.0], [0.0, 1.0]], 40, 1),
    )
    .unwrap();
    model
}

#[test]
fn a_damage_inputs_fine_tune_changes_only_the_damage_weights_and_fits_the_new_damage() {
    let served = two_regime_model();
    let new_damage = damage_regime_replay(&[[1.0, 0.0]], 8, 2);
    let held_out = damage_regime_replay(&[[1.0, 0.0]], 4, 3);
    let mut tuned = served.clone();
    tuned.config.epochs = 10;
    tuned.config.learning_rate = 1e-2;
    let options = FineTuneOptions {
        trainable: Trainable::DamageInputs,
        anchor: 0.0,
    };
    fine_tune_with(&mut tuned, &new_damage, &options).unwrap();
    let (before, after) = (
        fast::PlainNet::of(&served.net),
        fast::PlainNet::of(&tuned.net),
    );
    // Input rows: the one kept state number, then the 2 damage numbers, then the action.
    let first = (&before.layers[0], &after.layers[0]);
    let (input, output) = (first.0.input, first.0.output);
    for member in 0..before.members {
        for row in 0..input {
            let at = (member * input + row) * output;
            let (was, is) = (
                &first.0.weights[at..at + output],
                &first.1.weights[at..at + output],
            );
            if (1..3).contains(&row) {
                assert_ne!(was, is, "member {member}'s damage row {row} did not train");
            } else {
                assert_eq!(was, is, "member {member}'s input row {row} changed");
            }
        }
    }
    assert_eq!(first.0.biases, first.1.biases);
    assert_eq!(before.layers[1..], after.layers[1..]);
    assert_eq!(before.bounds, after.bounds);
    let (mse_before, mse_after) = (
        one_step_mse(&served, &held_out),
        one_step_mse(&tuned, &held_out),
    );
    eprintln!(
        "new damage's held-out MSE: served {mse_before:.4}, damage-input fine-tune {mse_after:.4}"
    );
    assert!(
        mse_after < 0.5 * mse_before,
        "held-out MSE {mse_before} -> {mse_after}"
    );
}

/// The pull must be strong next to the NLL's gradients to restrain Adam, whose steps move every
/// weight by about the learning rate: on this system an anchor of 1 changes the distance by 1%,
/// 100 by 23%, 1e4 by 79% (measured when this test was written).
#[test]
fn an_anchored_fine_tune_stays_nearer_the_served_weights_and_forgets_less() {
    let served = two_regime_model();
    let new_damage = damage_regime_replay(&[[1.0, 0.0]], 8, 2);
    let new_held_out = damage_regime_replay(&[[1.0, 0.0]], 4, 3);
    let known = damage_regime_replay(&[[1.0, 1.0], [0.0, 1.0]], 4, 3);
    let mut runs = Vec::new();
    for anchor in [0.0, 1e4] {
        let mut tuned = served.clone();
        tuned.config.epochs = 10;
        let options = FineTuneOptions {
            trainable: Trainable::All,
            anchor,
        };
        fine_tune_with(&mut tuned, &new_damage, &options).unwrap();
        runs.push((
            weight_distance(&served, &tuned),
            one_step_mse(&tuned, &known),
            one_step_mse(&tuned, &new_held_out),
        ));
    }
    let served_new = one_step_mse(&served, &new_held_out);
    eprintln!(
        "(distance from the served weights, known damages' MSE, new damage's MSE): served (0, {:.4}, {served_new:.4}), free {:?}, anchored {:?}",
        one_step_mse(&served, &known),
        runs[0],
        runs[1]
    );
    let (free, anchored) = (runs[0], runs[1]);
    assert!(
        anchored.0 < 0.4 * free.0,
        "anchored distance {} vs free {}",
        anchored.0,
        free.0
    );
    assert!(
        anchored.1 < 0.4 * free.1,
        "known damages' MSE: anchored {} vs free {}",
        anchored.1,
        free.1
    );
    assert!(
        anchored.2 < 0.5 * served_new,
        "the anchored fine-tune must still learn the new damage: {served_new} -> {}",
        anchored.2
    );
}

#[test]
fn a_bad_fine_tune_setting_is_a_clear_error() {
    let replay = damage_regime_replay(&[[1.0, 0.0]], 4, 2);
    let mut model =
        DynamicsModel::new(small_config(2, 1, true, 1), StateLayout::plain(1, 1, 2)).unwrap();
    for anchor in [f64::NAN, -1.0, f64::INFINITY] {
        let options = FineTuneOptions {
            trainable: Trainable::All,
            anchor,
        };
        let err = fine_tune_with(&mut model, &replay, &options).unwrap_err();
        assert!(
            matches!(&err, ModelError::Config(m) if m.contains("anchor")),
            "{err}"
        );
    }
    let mut blind =
        DynamicsModel::new(small_config(2, 1, false, 1), StateLayout::plain(1, 1, 2)).unwrap();
    let options = FineTuneOptions {
        trainable: Trainable::DamageInputs,
        anchor: 0.0,
    };
    let err = fine_tune_with(&mut blind, &replay, &options).unwrap_err();
    assert!(err.to_string().contains("use_damage"), "{err}");
}
