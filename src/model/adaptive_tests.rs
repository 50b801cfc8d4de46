//! GrBAL and ReBAL on a family of systems with a hidden parameter: v' = 0.8 v + g a,
//! p' = p + 0.1 v', where the gain g differs per episode (uniform in [-1.5, 1.5]) and nothing in
//! the input reveals it. A model trained on the mix can only predict the average gain; an
//! adaptive model must infer g from the episode.

use burn::optim::GradientsParams;
use burn::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::dynamics::cpu_device;
use super::grbal::{self, GrbalAdapter, GrbalConfig, TaskParams};
use super::rebal::{self, FastRecurrent, RebalConfig, RecurrentModel};
use super::{fit, DynamicsModel, ModelConfig, ModelKind, ReplayBuffer, StateLayout};

const STEPS: usize = 64;

fn layout() -> StateLayout {
    StateLayout::plain(2, 1, 0)
}

/// `episodes` episodes of `STEPS` random-action steps, each with its own gain; returns the gains.
fn family(episodes: usize, seed: u64) -> (ReplayBuffer, Vec<f32>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut replay = ReplayBuffer::new(2, 1, 0);
    let mut gains = Vec::new();
    for episode in 0..episodes {
        let gain: f32 = rng.gen_range(-1.5..1.5);
        gains.push(gain);
        let mut state = [rng.gen_range(-1.0..1.0f32), rng.gen_range(-1.0..1.0f32)];
        for _ in 0..STEPS {
            let action = [rng.gen_range(-1.0..1.0f32)];
            let v = 0.8 * state[1] + gain * action[0] + rng.gen_range(-0.01..0.01f32);
            let next = [state[0] + 0.1 * v, v];
            replay
                .push(episode as u64, &state, &action, &next, &[])
                .unwrap();
            state = next;
        }
    }
    (replay, gains)
}

/// Rows `first..first + n` of segment `segment`: (states, actions, next states).
fn rows(
    replay: &ReplayBuffer,
    segment: usize,
    first: usize,
    n: usize,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let (mut s, mut a, mut next) = (Vec::new(), Vec::new(), Vec::new());
    for i in first..first + n {
        s.extend_from_slice(replay.state(segment, i));
        a.extend_from_slice(replay.action(segment, i));
        next.extend_from_slice(replay.state(segment, i + 1));
    }
    (s, a, next)
}

fn mse(predicted: &[f32], target: &[f32]) -> f64 {
    predicted
        .iter()
        .zip(target)
        .map(|(p, t)| ((p - t) as f64).powi(2))
        .sum::<f64>()
        / target.len() as f64
}

fn small_mlp(seed: u64) -> ModelConfig {
    ModelConfig {
        hidden: vec![32, 32],
        weight_decay: vec![0.0; 3],
        epochs: 60,
        patience: 0,
        batch_size: 64,
        seed,
        ..ModelConfig::default()
    }
}

/// A deterministic MLP trained on the mix: the non-adaptive reference.
fn non_adaptive(train: &ReplayBuffer) -> DynamicsModel {
    let config = ModelConfig {
        kind: ModelKind::Vanilla,
        use_damage: false,
        future_steps: 1,
        ..small_mlp(1)
    };
    let mut model = DynamicsModel::new(config, layout()).unwrap();
    fit(&mut model, train).unwrap();
    model
}

fn non_adaptive_error(model: &DynamicsModel, test: &ReplayBuffer, first: usize, n: usize) -> f64 {
    let fast = super::FastEnsemble::from_model(model);
    let errors: Vec<f64> = (0..test.segments().len())
        .map(|seg| {
            let (s, a, next) = rows(test, seg, first, n);
            mse(&fast.predict(&s, &[], &a, n).unwrap().mean_next, &next)
        })
        .collect();
    errors.iter().sum::<f64>() / errors.len() as f64
}

#[test]
fn the_hand_written_inner_gradient_is_burns_autodiff_gradient() {
    let device = cpu_device().autodiff();
    let model = DynamicsModel::new(
        ModelConfig {
            kind: ModelKind::Vanilla,
            use_damage: false,
            hidden: vec![8, 8],
            weight_decay: vec![0.0; 3],
            ..ModelConfig::default()
        },
        layout(),
    )
    .unwrap();
    let net = model.net.clone().to_device(&device).train();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let mut random = |n: usize| -> Vec<f32> { (0..n).map(|_| rng.gen_range(-1.0..1.0)).collect() };
    let (k, width) = (5, 3);
    let x = Tensor::<3>::from_data(TensorData::new(random(k * width), [1, k, width]), &device);
    let y = Tensor::<3>::from_data(TensorData::new(random(k * 2), [1, k, 2]), &device);
    let params = TaskParams {
        weights: net.weights.iter().map(|w| w.val()).collect(),
        biases: net.biases.iter().map(|b| b.val()).collect(),
    };
    let by_hand = grbal::mse_gradients(&params, x.clone(), y.clone());
    let autodiff = GradientsParams::from_grads(
        grbal::task_mse(&params, x.clone(), y.clone())
            .sum()
            .backward(),
        &net,
    );
    let values = |t: Tensor<3>| t.to_data().convert::<f32>().try_to_vec::<f32>().unwrap();
    for (l, w) in net.weights.iter().enumerate() {
        let expected: Tensor<3> = autodiff.get(w.id).unwrap();
        let (a, b) = (values(by_hand.weights[l].clone()), values(expected));
        assert!(
            a.iter().zip(&b).all(|(a, b)| (a - b).abs() < 1e-5),
            "layer {l} weights: {a:?} vs {b:?}"
        );
    }

    // The plain-array version used at run time agrees with both.
    let plain = GrbalAdapter::new(&model, &GrbalConfig::default());
    let (dw, db) = grbal::plain_mse_gradients(
        plain.meta_weights(),
        &values(x.clone()),
        &values(y.clone()),
        k,
    );
    for l in 0..dw.len() {
        let (a, b) = (values(by_hand.weights[l].clone()), &dw[l]);
        assert!(
            a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-5),
            "layer {l} plain weights"
        );
        let (a, b) = (values(by_hand.biases[l].clone()), &db[l]);
        assert!(
            a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-5),
            "layer {l} plain biases"
        );
    }

    // Second order: the outer gradient through the inner step differs from first-order MAML's.
    let outer = |first_order: bool| {
        let adapted = grbal::adapt(&params, x.clone(), y.clone(), 0.5, 1, first_order);
        let grads = GradientsParams::from_grads(
            grbal::task_mse(&adapted, x.clone(), y.clone())
                .sum()
                .backward(),
            &net,
        );
        values(grads.get::<3>(net.weights[0].id).unwrap())
    };
    let (second, first) = (outer(false), outer(true));
    eprintln!(
        "outer gradient, second vs first order: {:?} vs {:?}",
        &second[..3],
        &first[..3]
    );
    assert!(
        second.iter().zip(&first).any(|(a, b)| (a - b).abs() > 1e-4),
        "the inner step's Hessian term is missing"
    );
}

#[test]
fn grbal_adapts_to_a_hidden_gain_and_beats_a_non_adaptive_model() {
    let (train, _) = family(48, 7);
    let (test, _) = family(16, 8);
    let config = GrbalConfig {
        adaptation_window: 16,
        evaluation_window: 16,
        inner_learning_rate: 0.1,
        epochs: 40,
        patience: 0,
        ..GrbalConfig::default()
    };
    let mut model = DynamicsModel::new(GrbalConfig::model_config(&small_mlp(2)), layout()).unwrap();
    let report = grbal::meta_fit(&mut model, &config, &train).unwrap();
    assert!(
        report.validation_mse_adapted.unwrap() < report.validation_mse_before.unwrap(),
        "{report:?}"
    );

    let adapter = GrbalAdapter::new(&model, &config);
    let (k, n) = (16, 16);
    let (mut before, mut after) = (0.0, 0.0);
    for seg in 0..test.segments().len() {
        let (s, a, next) = rows(&test, seg, 0, k);
        let adapted = adapter.adapt(&s, &a, &next, k).unwrap();
        let (s, a, next) = rows(&test, seg, k, n);
        before += mse(
            &adapter
                .unadapted()
                .predict(&s, &[], &a, n)
                .unwrap()
                .mean_next,
            &next,
        );
        after += mse(&adapted.predict(&s, &[], &a, n).unwrap().mean_next, &next);
    }
    let segments = test.segments().len() as f64;
    let (before, after) = (before / segments, after / segments);
    let reference = non_adaptive_error(&non_adaptive(&train), &test, k, n);
    eprintln!("GrBAL on the gain family: before {before:.4}, adapted {after:.4}, non-adaptive {reference:.4}");
    assert!(after < 0.7 * before, "adapted {after} vs before {before}");
    assert!(
        after < 0.7 * reference,
        "adapted {after} vs non-adaptive {reference}"
    );
}

#[test]
fn rebal_error_falls_along_the_episode_and_beats_a_non_adaptive_model() {
    let (train, _) = family(48, 7);
    let (test, _) = family(16, 8);
    let config = RebalConfig {
        hidden_units: 32,
        head_hidden: vec![32],
        window: 8,
        windows_per_sequence: 4,
        batch_size: 16,
        epochs: 60,
        patience: 0,
        seed: 3,
        ..RebalConfig::default()
    };
    let mut model = RecurrentModel::new(config, layout()).unwrap();
    let report = rebal::fit(&mut model, &train).unwrap();
    assert!(
        report.validation_mse.is_some_and(f64::is_finite),
        "{report:?}"
    );

    // Real-unit errors along each test episode, the LSTM state carried from the start, on the
    // fast path the planner uses.
    let fast = FastRecurrent::from_model(&model);
    let mut per_step = vec![0.0; STEPS];
    for seg in 0..test.segments().len() {
        let mut latent = vec![0.0; fast.latent_dim()];
        for (t, error) in per_step.iter_mut().enumerate() {
            let (s, a, next) = rows(&test, seg, t, 1);
            let (mut predicted, mut next_latent) = (vec![0.0; 2], vec![0.0; fast.latent_dim()]);
            fast.step(&s, &latent, &a, 1, &mut predicted, &mut next_latent)
                .unwrap();
            *error += mse(&predicted, &next) / test.segments().len() as f64;
            latent = next_latent;
        }
    }
    let mean = |r: std::ops::Range<usize>| per_step[r.clone()].iter().sum::<f64>() / r.len() as f64;
    let (early, late) = (mean(0..2), mean(16..48));
    let reference = non_adaptive_error(&non_adaptive(&train), &test, 16, 32);
    eprintln!("ReBAL on the gain family: steps 0-1 {early:.4}, steps 16-47 {late:.4}, non-adaptive {reference:.4}");
    assert!(
        late < 0.5 * early,
        "error late in the episode {late} vs at its start {early}"
    );
    assert!(
        late < 0.7 * reference,
        "ReBAL {late} vs non-adaptive {reference}"
    );

    // A checkpoint round trip keeps the predictions.
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rebal.safetensors");
    model.save(&path).unwrap();
    let loaded = RecurrentModel::load(&path).unwrap();
    let (s, a, _) = rows(&test, 0, 0, 4);
    let run = |m: &FastRecurrent| {
        let latent = vec![0.1; 4 * m.latent_dim()];
        let (mut next, mut next_latent) = (vec![0.0; 8], vec![0.0; 4 * m.latent_dim()]);
        m.step(&s, &latent, &a, 4, &mut next, &mut next_latent)
            .unwrap();
        (next, next_latent)
    };
    assert_eq!(run(&fast), run(&FastRecurrent::from_model(&loaded)));
    std::fs::write(&path, b"not a checkpoint").unwrap();
    assert!(RecurrentModel::load(&path)
        .unwrap_err()
        .to_string()
        .contains("not a safetensors file"));
}

#[test]
fn the_fast_recurrent_cell_matches_burns() {
    let (train, _) = family(4, 1);
    let config = RebalConfig {
        hidden_units: 8,
        head_hidden: vec![8],
        window: 4,
        windows_per_sequence: 2,
        epochs: 1,
        ..RebalConfig::default()
    };
    let mut model = RecurrentModel::new(config, layout()).unwrap();
    rebal::fit(&mut model, &train).unwrap();
    let fast = FastRecurrent::from_model(&model);
    let device = cpu_device();
    let (mut h, mut c) = (
        Tensor::<2>::zeros([1, 8], &device),
        Tensor::<2>::zeros([1, 8], &device),
    );
    let mut latent = vec![0.0; fast.latent_dim()];
    let values = |t: Tensor<2>| t.to_data().convert::<f32>().try_to_vec::<f32>().unwrap();
    for t in 0..20 {
        let (s, a, _) = rows(&train, 0, t, 1);
        // burn: normalised input -> normalised change.
        let x: Vec<f32> = s
            .iter()
            .chain(&a)
            .zip(&model.input_norm.mean)
            .zip(&model.input_norm.std)
            .map(|((v, m), sd)| (v - m) / sd)
            .collect();
        let prediction;
        (prediction, h, c) = model.net.step(
            Tensor::<2>::from_data(TensorData::new(x, [1, 3]), &device),
            h,
            c,
        );
        let burn_next: Vec<f32> = values(prediction)
            .iter()
            .enumerate()
            .map(|(j, v)| s[j] + v * model.target_norm.std[j] + model.target_norm.mean[j])
            .collect();
        let (mut fast_next, mut next_latent) = (vec![0.0; 2], vec![0.0; fast.latent_dim()]);
        fast.step(&s, &latent, &a, 1, &mut fast_next, &mut next_latent)
            .unwrap();
        for j in 0..2 {
            assert!(
                (fast_next[j] - burn_next[j]).abs() < 1e-4 * (1.0 + burn_next[j].abs()),
                "step {t}: fast {fast_next:?} vs burn {burn_next:?}"
            );
        }
        let burn_latent: Vec<f32> = values(h.clone())
            .into_iter()
            .chain(values(c.clone()))
            .collect();
        for (f, b) in next_latent.iter().zip(&burn_latent) {
            assert!(
                (f - b).abs() < 1e-4,
                "step {t}: recurrent state {next_latent:?} vs {burn_latent:?}"
            );
        }
        latent = next_latent;
    }
}
