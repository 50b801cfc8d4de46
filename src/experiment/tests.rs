//! The runner end to end on `configs/smoke.toml`, resume, and config errors.

use std::ops::ControlFlow;
use std::path::{Path, PathBuf};

use super::store::read_metrics;
use super::*;

fn config_path(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("configs")
        .join(name)
}

fn smoke() -> ResolvedConfig {
    ExperimentConfig::load(&config_path("smoke.toml")).unwrap()
}

/// Every ensemble member's weights, as plain values, to compare two models.
fn weight_values(model: &crate::model::DynamicsModel) -> Vec<Vec<f32>> {
    model
        .net
        .weights
        .iter()
        .map(|w| crate::model::ensemble::tensor_values(&w.val()).0)
        .collect()
}

/// The smoke config cut to one iteration, trained into `dir/first`: the run a fine-tune starts
/// from. Returns the config (to change for the fine-tune) and the run's folder.
fn one_iteration_run(dir: &Path) -> (ResolvedConfig, PathBuf) {
    let mut config = smoke();
    config.run.iterations = 1;
    let first = dir.join("first");
    train(&config, &first, false, &mut |_| ControlFlow::Continue(())).unwrap();
    (config, first)
}

#[test]
fn smoke_config_runs_train_experiment_and_report() {
    let dir = tempfile::tempdir().unwrap();
    let config = smoke();
    let out = dir.path().join("train");
    let summary = train(&config, &out, false, &mut |_| ControlFlow::Continue(())).unwrap();
    assert_eq!(summary.iterations, 2);
    for file in [
        "metrics.csv",
        "progress.json",
        "replay.safetensors",
        "model.safetensors",
        "config.resolved.toml",
        "checkpoints/iter-001.safetensors",
    ] {
        assert!(out.join(file).is_file(), "train did not write {file}");
    }
    let rows = read_metrics(&out.join("metrics.csv")).unwrap();
    // 2 iterations x (1 train + 1 unseen single + 1 unseen pair) cases.
    assert_eq!(rows.len(), 6);
    assert!(rows.iter().all(
        |r| r.episode_reward.is_finite() && r.model_validation_nll.is_some_and(f64::is_finite)
    ));
    assert!(crate::model::checkpoint::load(&out.join("model.safetensors")).is_ok());
    // A second plain run into the same folder is refused rather than overwriting it.
    assert!(
        train(&config, &out, false, &mut |_| ControlFlow::Continue(()))
            .unwrap_err()
            .to_string()
            .contains("--resume")
    );

    let exp = dir.path().join("experiment");
    run_comparison(&config, &exp, &mut |_, _, _| {}).unwrap();
    assert_eq!(
        config.experiment.methods,
        Method::all(),
        "the smoke test covers every method"
    );
    for method in Method::all() {
        for seed in [0, 1, 2] {
            let rows = read_metrics(&run_dir(&exp, method, seed).join("metrics.csv")).unwrap();
            assert_eq!(rows.len(), 6, "{method} seed {seed}");
        }
    }
    // The trot reference: the methods' evaluation cases and reset seeds, at the last iteration.
    for seed in [0, 1, 2] {
        let trot = read_metrics(&reference::trot_dir(&exp, seed).join("metrics.csv")).unwrap();
        let proposed = read_metrics(&run_dir(&exp, Method::Proposed, seed).join("metrics.csv"))
            .unwrap()
            .into_iter()
            .filter(|r| r.iteration == 1)
            .collect::<Vec<_>>();
        let case = |r: &store::MetricRow| (r.iteration, r.split.clone(), r.damage.clone());
        assert_eq!(
            trot.iter().map(case).collect::<Vec<_>>(),
            proposed.iter().map(case).collect::<Vec<_>>()
        );
        assert!(trot
            .iter()
            .all(|r| r.distance_x.is_finite() && r.falls.is_some()));
        // Re-run in process: the same rows (seeded resets, a deterministic gait).
        let again = reference::trot_rows(&config.for_run(Method::Proposed, seed)).unwrap();
        assert_eq!(
            again.into_iter().map(|(r, _, _)| r).collect::<Vec<_>>(),
            trot
        );
    }
    // proposed-estimated trains proposed's model (collection is told the truth) and differs only
    // in planning its evaluation episodes with the estimate.
    for seed in [0, 1, 2] {
        let read =
            |method| std::fs::read(run_dir(&exp, method, seed).join("model.safetensors")).unwrap();
        let (proposed, estimated) = (read(Method::Proposed), read(Method::ProposedEstimated));
        // The same tensors, bit for bit (the headers' key order may differ).
        let tensors = |bytes| {
            let file = safetensors::SafeTensors::deserialize(bytes).unwrap();
            let mut named: Vec<(String, Vec<u8>)> = file
                .tensors()
                .into_iter()
                .map(|(name, view)| (name, view.data().to_vec()))
                .collect();
            named.sort();
            named
        };
        assert!(
            tensors(&proposed) == tensors(&estimated),
            "seed {seed}: the two methods trained different models"
        );
        // proposed-mirror collects what proposed collects in iteration 0 (both explore) and
        // fits on those transitions and their mirror images: the same data, another model.
        let checkpoint = |method: Method| {
            std::fs::read(
                run_dir(&exp, method, seed)
                    .join("checkpoints")
                    .join("iter-000.safetensors"),
            )
            .unwrap()
        };
        let replay = |method: Method| {
            store::load_replay(
                &run_dir(&exp, method, seed).join("replay.safetensors"),
                usize::MAX,
            )
            .unwrap()
        };
        assert_eq!(
            replay(Method::Proposed).segments()[0],
            replay(Method::ProposedMirror).segments()[0],
            "seed {seed}: iteration 0's first robot collected different data"
        );
        assert!(
            tensors(&checkpoint(Method::Proposed)) != tensors(&checkpoint(Method::ProposedMirror)),
            "seed {seed}: proposed-mirror fitted proposed's model: no mirror images"
        );
    }
    // The final evaluation keeps the full state (`run.full_state = "last"`), in the format
    // `hobble render --physics` reads.
    let trajectories = run_dir(&exp, Method::Proposed, 0).join("trajectories");
    let last = std::fs::read_dir(&trajectories)
        .unwrap()
        .map(|e| e.unwrap().path())
        .max()
        .unwrap();
    let physics: Vec<_> = std::fs::read_dir(&last)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().ends_with(".physics.csv"))
        .collect();
    assert!(!physics.is_empty(), "no physics.csv in {}", last.display());
    let clips = crate::render::sources::physics_clips(&physics[0], &Default::default(), 8).unwrap();
    assert_eq!(clips.len(), 1);
    assert!(
        clips[0].title.starts_with("proposed "),
        "{}",
        clips[0].title
    );
    assert!(clips[0].poses.len() > 2);
    let report = crate::report::experiment::write_report(&exp).unwrap();
    for file in [
        "reward_curves_train.png",
        "reward_curves_test.png",
        "trajectories_proposed.png",
        "trajectories_vanilla-dm.png",
        "trajectories_grbal.png",
        "trajectories_rebal.png",
        "trajectories_proposed-estimated.png",
    ] {
        let bytes = std::fs::read(exp.join(file)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{file}");
    }
    let summary = std::fs::read_to_string(exp.join("summary.md")).unwrap();
    assert!(summary.contains("unseen / training") && summary.contains("Welch"));
    assert_eq!(report.t_tests.len(), 8, "proposed vs the eight others");
    assert!(report
        .t_tests
        .iter()
        .all(|t| (0.0..=1.0).contains(&t.p_value)));
    // One sample per seed: 3 seeds, on reward, distance and falls (new runs have all three).
    assert!(summary.contains("one sample per seed"));
    assert!(summary.contains("trot (reference)"));
    assert_eq!(
        report.seed_comparisons.len(),
        3 * 9,
        "3 metrics x (8 methods + the trot)"
    );
    for c in &report.seed_comparisons {
        assert_eq!((c.proposed.seeds, c.other.seeds), (3, 3), "{c:?}");
        for p in [c.welch_p, c.mann_whitney_p].into_iter().flatten() {
            assert!((0.0..=1.0).contains(&p), "{c:?}");
        }
        if let Some((low, high)) = c.ci95 {
            assert!(
                low <= c.difference + 1e-9 && c.difference <= high + 1e-9,
                "{c:?}"
            );
        }
    }
    let curves = std::fs::read_to_string(exp.join("curves.csv")).unwrap();
    assert_eq!(
        curves.lines().count(),
        1 + 9 * 2 * 2,
        "header + methods x splits x iterations"
    );
    let _: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(exp.join("report.json")).unwrap()).unwrap();

    // Committed results keep metrics, config and trajectories, not the progress marker, replay or
    // checkpoints. Running the experiment again over them keeps a complete run as it is and
    // refuses to overwrite one that stops short (it once restarted both from scratch).
    let committed = |method, seed| {
        let dir = run_dir(&exp, method, seed);
        for file in ["progress.json", "replay.safetensors", "model.safetensors"] {
            std::fs::remove_file(dir.join(file)).unwrap();
        }
        std::fs::remove_dir_all(dir.join("checkpoints")).unwrap();
        dir
    };
    let complete = committed(Method::Proposed, 0);
    let metrics_before = std::fs::read(complete.join("metrics.csv")).unwrap();
    let mut iterations_run = Vec::new();
    run_comparison(&config, &exp, &mut |method, seed, _| {
        iterations_run.push((method, seed))
    })
    .unwrap();
    assert_eq!(iterations_run, vec![], "every run was complete");
    assert_eq!(
        std::fs::read(complete.join("metrics.csv")).unwrap(),
        metrics_before
    );

    let short = committed(Method::Proposed, 1);
    let mut rows = read_metrics(&short.join("metrics.csv")).unwrap();
    rows.retain(|r| r.iteration == 0);
    store::write_metrics(&short.join("metrics.csv"), &rows).unwrap();
    let short_metrics = std::fs::read(short.join("metrics.csv")).unwrap();
    let error = run_comparison(&config, &exp, &mut |_, _, _| {}).unwrap_err();
    assert!(
        error.to_string().contains("no progress marker")
            && error.to_string().contains(&short.display().to_string()),
        "{error:#}"
    );
    assert_eq!(
        std::fs::read(short.join("metrics.csv")).unwrap(),
        short_metrics
    );

    // The report leaves the unfinished run out of every table, and says so.
    let report = crate::report::experiment::write_report(&exp).unwrap();
    assert_eq!(report.unfinished.len(), 1, "{:?}", report.unfinished);
    let unfinished = &report.unfinished[0];
    assert_eq!(
        (
            unfinished.label.as_str(),
            unfinished.seed,
            unfinished.last_iteration
        ),
        ("proposed", 1, Some(0))
    );
    assert!(report
        .seed_comparisons
        .iter()
        .all(|c| c.proposed.seeds == 2));
    let summary = std::fs::read_to_string(exp.join("summary.md")).unwrap();
    assert!(
        summary
            .contains("left out of every table and figure:** proposed seed 1 (iteration 0 of 0-1)"),
        "{summary}"
    );

    // A method run into a folder of its own is compared with the main folder's runs through
    // `--include`, when both ran the same recipe.
    let alone = dir.path().join("alone");
    copy_dir(
        &exp.join(Method::NoFuture.name()),
        &alone.join(Method::NoFuture.name()),
    );
    let recipe = std::fs::read_to_string(exp.join("experiment.resolved.toml")).unwrap();
    std::fs::write(alone.join("experiment.resolved.toml"), &recipe).unwrap();
    let report =
        crate::report::experiment::write_report_including(&alone, std::slice::from_ref(&exp))
            .unwrap();
    let against: Vec<&str> = report.t_tests.iter().map(|t| t.method.as_str()).collect();
    assert!(against.contains(&"no-future"), "{against:?}");
    assert_eq!(
        report.unfinished.len(),
        1,
        "the included folder's unfinished run"
    );
    assert!(report
        .seed_comparisons
        .iter()
        .all(|c| c.proposed.seeds == 2));
    let summary = std::fs::read_to_string(alone.join("summary.md")).unwrap();
    assert!(
        summary.contains(&format!("--include {}", exp.display()))
            && summary.contains("Runs of proposed, proposed-estimated"),
        "{summary}"
    );
    std::fs::write(
        alone.join("experiment.resolved.toml"),
        recipe.replace("iterations = 2", "iterations = 3"),
    )
    .unwrap();
    let error =
        crate::report::experiment::write_report_including(&alone, std::slice::from_ref(&exp))
            .unwrap_err();
    assert!(error.to_string().contains("different recipes"), "{error:#}");
}

#[test]
fn resume_after_an_interruption_gives_the_uninterrupted_results() {
    let dir = tempfile::tempdir().unwrap();
    let config = smoke();
    let whole = dir.path().join("whole");
    train(&config, &whole, false, &mut |_| ControlFlow::Continue(())).unwrap();

    let parts = dir.path().join("parts");
    let first = train(&config, &parts, false, &mut |_| ControlFlow::Break(())).unwrap();
    assert_eq!(first.iterations, 1, "stopped after the first iteration");
    let after_first = store::RunFiles::new(&parts)
        .unwrap()
        .read_progress()
        .unwrap()
        .unwrap();
    let second = train(&config, &parts, true, &mut |_| ControlFlow::Continue(())).unwrap();
    assert_eq!(second.resumed_from, Some(1));

    // A crash after iteration 1 wrote its model, replay and metrics but before its progress
    // marker: the newer files are rolled back and iteration 1 reruns to the same result.
    let crashed = dir.path().join("crashed");
    copy_dir(&whole, &crashed);
    store::RunFiles::new(&crashed)
        .unwrap()
        .write_progress(&after_first)
        .unwrap();
    train(&config, &crashed, true, &mut |_| ControlFlow::Continue(())).unwrap();

    let strip = |rows: Vec<store::MetricRow>| {
        rows.into_iter()
            .map(|mut r| {
                r.wall_seconds = 0.0;
                r
            })
            .collect::<Vec<_>>()
    };
    let a = strip(read_metrics(&whole.join("metrics.csv")).unwrap());
    let b = strip(read_metrics(&parts.join("metrics.csv")).unwrap());
    assert_eq!(a, b, "a resumed run must reproduce the uninterrupted one");
    let c = strip(read_metrics(&crashed.join("metrics.csv")).unwrap());
    assert_eq!(
        a, c,
        "a run resumed after a crash mid-write must reproduce the uninterrupted one"
    );
    let wa = crate::model::checkpoint::load(&whole.join("model.safetensors")).unwrap();
    let wb = crate::model::checkpoint::load(&parts.join("model.safetensors")).unwrap();
    assert!(
        weight_values(&wa) == weight_values(&wb),
        "final weights differ after resume"
    );
}

/// A fine-tune starts from another run's transitions and weights, and its teacher robots (MPC on
/// the simulator) add episodes of the training set's damaged cases.
#[test]
fn a_fine_tune_starts_from_a_run_and_adds_teacher_episodes() {
    let dir = tempfile::tempdir().unwrap();
    let (mut config, first) = one_iteration_run(dir.path());
    let before = store::load_replay(&first.join("replay.safetensors"), usize::MAX).unwrap();

    config.run.teacher_robots = 2;
    config.run.path_length = 8;
    config.run.initial_replay = Some(first.join("replay.safetensors"));
    config.run.initial_checkpoint = Some(first.join("model.safetensors"));
    let second = dir.path().join("second");
    train(&config, &second, false, &mut |_| ControlFlow::Continue(())).unwrap();
    let after = store::load_replay(&second.join("replay.safetensors"), usize::MAX).unwrap();
    assert!(
        after.len() > before.len(),
        "{} vs {}",
        after.len(),
        before.len()
    );
    let teachers: Vec<_> = after
        .segments()
        .iter()
        .filter(|s| s.episode >= 2_000_000)
        .collect();
    assert_eq!(teachers.len(), 2, "one segment per teacher robot");
    for segment in teachers {
        assert!(
            segment.context.contains(&0.0),
            "teachers collect under a damage: {:?}",
            segment.context
        );
    }
    // The run's first segments are the initial replay's, unchanged.
    assert_eq!(after.segments()[0].states, before.segments()[0].states);

    // The run's training keys may differ from the checkpoint's: they train its weights.
    config.run.teacher_robots = 0;
    config.model.future_steps += 1;
    config.model.epochs += 1;
    let retrained = dir.path().join("retrained");
    train(&config, &retrained, false, &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap();
    let saved = crate::model::checkpoint::load(&retrained.join("model.safetensors")).unwrap();
    assert_eq!(saved.config, config.model, "trained with the run's keys");

    // A checkpoint of another network is refused, its path and the key named.
    config.model.hidden = vec![8];
    config.model.weight_decay = vec![1e-4, 1e-4];
    config.run.initial_replay = None;
    let error = train(&config, &dir.path().join("third"), false, &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap_err();
    let message = format!("{error:#}");
    assert!(
        message.contains("initial_checkpoint") && message.contains("`hidden`"),
        "{message}"
    );
}

/// `run.fine_tune` retrains as the model-server does: the starting checkpoint's normalisers stay
/// while its weights move; without it, the normalisers are refitted to the run's data.
#[test]
fn run_fine_tune_keeps_the_initial_checkpoint_s_normalisers() {
    let dir = tempfile::tempdir().unwrap();
    let (mut config, first) = one_iteration_run(dir.path());
    let start = crate::model::checkpoint::load(&first.join("model.safetensors")).unwrap();

    // The second run's robots plan with the checkpoint (the first's explored), so its data on top
    // of the first's have other statistics.
    config.run.initial_replay = Some(first.join("replay.safetensors"));
    config.run.initial_checkpoint = Some(first.join("model.safetensors"));
    let mut outcome = Vec::new();
    for fine_tune in [None, Some(crate::model::FineTuneOptions::default())] {
        config.run.fine_tune = fine_tune;
        let out = dir
            .path()
            .join(format!("fine-tune-{}", fine_tune.is_some()));
        train(&config, &out, false, &mut |_| ControlFlow::Continue(())).unwrap();
        let after = crate::model::checkpoint::load(&out.join("model.safetensors")).unwrap();
        assert!(
            weight_values(&after) != weight_values(&start),
            "the weights must train"
        );
        outcome.push((
            after.input_norm == start.input_norm,
            after.target_norm == start.target_norm,
        ));
    }
    assert_eq!(
        outcome,
        [(false, false), (true, true)],
        "(input, target) normalisers unchanged: refit, then fine-tune"
    );

    // It needs a checkpoint whose normalisers it keeps, and an ensemble method.
    config.run.initial_checkpoint = None;
    let error = config.validate().unwrap_err();
    assert!(error.contains("initial_checkpoint"), "{error}");
    config.run.initial_checkpoint = Some(first.join("model.safetensors"));
    config.method = Method::Grbal;
    let error = config.validate().unwrap_err();
    assert!(error.contains("grbal"), "{error}");
}

#[test]
fn mirror_augmentation_adds_each_segment_s_mirror_image() {
    let mirror = crate::sim::mirror::Mirror::for_robot(
        &crate::robot::RobotDescription::quadruped().unwrap(),
    )
    .unwrap();
    let mut replay = crate::model::ReplayBuffer::new(26, 8, 8);
    let state = |k: f32| -> Vec<f32> { (0..26).map(|i| i as f32 * 0.1 + k).collect() };
    let mut damage = vec![1.0f32; 8];
    damage[1] = 0.0;
    for t in 0..3 {
        let action: Vec<f32> = (0..8).map(|m| (m + t) as f32 * 0.1).collect();
        replay
            .push(
                7,
                &state(t as f32),
                &action,
                &state(t as f32 + 1.0),
                &damage,
            )
            .unwrap();
    }
    let out = trainer::with_mirror_images(&replay, &mirror).unwrap();
    // A mirror of another robot does not fit this replay.
    let hexapod = crate::sim::env::describe(&crate::sim::EnvConfig {
        asset: Some(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/hexapod.xml")),
        ..crate::sim::EnvConfig::default()
    })
    .unwrap();
    let other = crate::sim::mirror::Mirror::for_robot(&hexapod).unwrap();
    assert!(trainer::with_mirror_images(&replay, &other).is_err());
    assert_eq!(out.len(), 6);
    let [original, image] = out.segments() else {
        panic!("one segment and its image: {:?}", out.segments().len());
    };
    assert_eq!(original, &replay.segments()[0]);
    assert_eq!(image.episode, 7 | (1 << 63));
    // Motor 1 (fl_knee) dead becomes motor 3 (fr_knee) dead.
    assert_eq!(image.context, mirror.motor_values(&damage));
    assert_eq!(image.context[3], 0.0);
    assert_eq!(&image.states[26..52], mirror.state(&state(1.0)).as_slice());
    assert_eq!(
        &image.actions[..8],
        mirror.motor_values(&original.actions[..8]).as_slice()
    );
}

#[test]
fn a_model_of_the_angular_velocity_state_trains_mirrors_and_plans() {
    use crate::sim::StateSet;
    let angular_velocity = crate::sim::StateRanges::for_motors(8).angular_velocity;
    let dir = tempfile::tempdir().unwrap();
    let mut config = smoke();
    config.model.state = StateSet::AngularVelocity;
    config.run.iterations = 1;
    config.run.mirror_augmentation = true;
    let out = dir.path().join("train");
    train(&config, &out, false, &mut |_| ControlFlow::Continue(())).unwrap();
    let model = crate::model::checkpoint::load(&out.join("model.safetensors")).unwrap();
    assert_eq!(model.layout.state_dim, 29);
    assert_eq!(model.config.state, StateSet::AngularVelocity);
    // The replay holds the simulator's angular velocity: the robot turns and sways while it
    // collects, so the three numbers after the paper's 26 are not all zero.
    let replay = store::load_replay(&out.join("replay.safetensors"), usize::MAX).unwrap();
    assert_eq!(replay.state_dim, 29);
    let segment = &replay.segments()[0];
    let spin: f32 = segment
        .states
        .chunks_exact(29)
        .map(|s| {
            s[angular_velocity.clone()]
                .iter()
                .map(|v| v.abs())
                .sum::<f32>()
        })
        .sum();
    assert!(spin > 0.1, "the replay's angular velocities sum to {spin}");
    // The planner feeds it the 29 numbers of a simulator observation.
    let mut env = crate::sim::RobotEnv::new(crate::sim::EnvConfig::default()).unwrap();
    let observation = env.reset(3);
    let mut mpc = crate::plan::MpcPolicy::new(
        config.planner.clone(),
        std::sync::Arc::new(crate::plan::EnsembleParticles::new(
            crate::model::FastEnsemble::from_model(&model),
        )),
        &config.reward,
        env.robot(),
        env.control_period(),
    )
    .unwrap();
    assert!(mpc.plan(&observation, 0).is_ok());
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        let target = to.join(entry.file_name());
        if entry.file_type().unwrap().is_dir() {
            copy_dir(&entry.path(), &target);
        } else {
            std::fs::copy(entry.path(), target).unwrap();
        }
    }
}

#[test]
fn invalid_configs_name_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let write = |name: &str, text: &str| {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        path
    };
    let inline = "[damage]\ntrain = [\"1\"]\ntest_single = [\"0\"]\ntest_pair = [\"0,5\"]\n";
    let cases = [
        (
            "unknown.toml",
            format!("bogus_key = 1\n{inline}"),
            "bogus_key",
        ),
        (
            "negative.toml",
            format!("[run]\niterations = -3\n{inline}"),
            "iterations",
        ),
        (
            "particles.toml",
            format!("[planner]\nparticles = 7\n{inline}"),
            "multiple of the ensemble size",
        ),
        (
            "motor.toml",
            "[damage]\ntrain = [\"12\"]\ntest_single = []\ntest_pair = []\n".to_string(),
            "unknown motor index 12",
        ),
        (
            "method.toml",
            format!("method = \"magic\"\n{inline}"),
            "magic",
        ),
        (
            "preset.toml",
            format!("planner_preset = \"turbo\"\n{inline}"),
            "turbo",
        ),
        (
            "planner_key.toml",
            format!("[planner]\nhorizn = 3\n{inline}"),
            "horizn",
        ),
        (
            "grbal_key.toml",
            format!("[grbal]\nadaption_window = 3\n{inline}"),
            "adaption_window",
        ),
        (
            "grbal_steps.toml",
            format!("[grbal]\nadaptation_window = 0\n{inline}"),
            "`grbal`: `adaptation_window` must be at least 1",
        ),
        (
            "rebal_lr.toml",
            format!("[rebal]\nlearning_rate = -1.0\n{inline}"),
            "`rebal`: `learning_rate`",
        ),
    ];
    for (name, text, expected) in cases {
        let err = ExperimentConfig::load(&write(name, &text))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(expected),
            "{name}: expected `{expected}` in: {err}"
        );
    }
    let err = ExperimentConfig::load(&dir.path().join("missing.toml"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("missing.toml"), "{err}");
    for name in [
        "paper.toml",
        "quick.toml",
        "quick-grbal-lr.toml",
        "smoke.toml",
    ] {
        ExperimentConfig::load(&config_path(name))
            .unwrap_or_else(|e| panic!("shipped {name}: {e}"));
    }
}

/// The oracle collects under every damage it is evaluated on; every other method under the
/// training set alone, and the default comparison leaves the oracle out.
#[test]
fn only_the_oracle_collects_under_the_unseen_damages() {
    let config = smoke();
    let sets = &config.damage;
    let oracle = Method::Oracle.collection_damages(sets);
    for damage in sets
        .train
        .iter()
        .chain(&sets.test_single)
        .chain(&sets.test_pair)
    {
        assert!(
            oracle.contains(damage),
            "the oracle never collects under {damage}"
        );
    }
    for method in Method::all().into_iter().filter(|m| *m != Method::Oracle) {
        assert_eq!(method.collection_damages(sets), sets.train, "{method}");
    }
    assert!(!config::ExperimentSection::default()
        .methods
        .contains(&Method::Oracle));
    assert_eq!("oracle".parse::<Method>().unwrap(), Method::Oracle);
}

/// `run.eval_all_cases_last`: the last iterations evaluate every case, earlier ones
/// `eval_cases_per_split` of each set, and they evaluate even off the `eval_every` grid.
#[test]
fn the_last_iterations_evaluate_every_case() {
    let mut config = smoke();
    config.run.iterations = 6;
    config.run.eval_every = 4;
    config.run.eval_cases_per_split = 1;
    config.run.eval_all_cases_last = 2;
    let all =
        config.damage.train.len() + config.damage.test_single.len() + config.damage.test_pair.len();
    let evaluated: Vec<usize> = (0..6).filter(|&i| config.evaluates(i)).collect();
    assert_eq!(evaluated, vec![3, 4, 5]);
    assert_eq!(config.eval_cases_at(3).len(), 3);
    assert_eq!(config.eval_cases_at(4).len(), all);
    assert_eq!(config.final_eval_cases(), config.eval_cases_at(5));
    config.run.eval_all_cases_last = 0;
    assert_eq!(config.final_eval_cases().len(), 3);
    assert_eq!((0..6).filter(|&i| config.evaluates(i)).count(), 2);
}

/// The damage probe on a model fitted to the training damages alone, scored on fresh data: the
/// true vector predicts a training damage better than the all-healthy one, and for a motor never
/// damaged in training it changes the prediction by next to nothing (its input entry was constant
/// in training, so nothing fitted its weights), which is what `hobble damage-probe` measures on
/// the standard run's models.
#[test]
fn the_damage_probe_finds_the_vector_informative_for_training_motors_and_inert_for_unseen() {
    use super::damage_probe::{
        collect_probe_data, damage_inputs, pooled_data, pooled_scale, probe_cases, probe_model,
        ProbeSpec,
    };
    use crate::model::{fit, DynamicsModel, ModelConfig};
    use crate::sim::{DamageSets, EnvConfig, StateSet};

    let sets = DamageSets::load(&config_path("damage_sets.toml")).unwrap();
    let env = EnvConfig::default();
    let spec = ProbeSpec {
        episodes: 3,
        seconds: 10.0,
        ..ProbeSpec::default()
    };
    let cases = probe_cases(&sets);
    let training: Vec<_> = cases
        .iter()
        .filter(|(split, _)| *split == "train")
        .cloned()
        .collect();
    let collected = collect_probe_data(&env, &training, StateSet::Paper, &spec).unwrap();
    let data = pooled_data(&collected).unwrap();
    let config = ModelConfig {
        ensemble_size: 2,
        hidden: vec![128, 128],
        weight_decay: vec![2.5e-5, 5e-5, 1e-4],
        future_steps: 1,
        batch_size: 64,
        epochs: 60,
        patience: 0,
        ..ModelConfig::default()
    };
    let mut model = DynamicsModel::new(
        config,
        crate::test_robots::quadruped_layout_with(StateSet::Paper),
    )
    .unwrap();
    fit(&mut model, &data).unwrap();

    let fresh = collect_probe_data(
        &env,
        &cases,
        StateSet::Paper,
        &ProbeSpec { seed: 1, ..spec },
    )
    .unwrap();
    // The healthy context replaces the vector and nothing else.
    let healthy = fresh[1].data.with_context_replaced(&[1.0; 8]).unwrap();
    assert_eq!(healthy.len(), fresh[1].data.len());
    assert!(healthy.segments().iter().all(|s| s.context == [1.0; 8]));
    assert_eq!(
        healthy.segments()[0].states,
        fresh[1].data.segments()[0].states
    );

    let scale = pooled_scale(&fresh).unwrap();
    let rows = probe_model(&model, "fitted", &fresh, &scale, 5).unwrap();
    let report: Vec<String> = rows
        .iter()
        .map(|r| format!("{} {}: {:+.3}", r.split, r.damage, r.one_step_gain()))
        .collect();
    for row in &rows {
        match row.split.as_str() {
            "train" if row.damage == "none" => assert_eq!(row.mse_true, row.mse_healthy),
            "train" => assert!(row.one_step_gain() > 0.1, "{report:#?}"),
            "test_single" => assert!(row.one_step_gain().abs() < 0.005, "{report:#?}"),
            _ => {}
        }
    }
    // Why: the training set breaks motors 1, 2, 4 and 7 only; the other entries never varied, and
    // their first-layer weights were left to weight decay.
    let inputs = damage_inputs(&model, "fitted");
    let varied: Vec<usize> = inputs
        .iter()
        .filter(|i| i.varied_in_training)
        .map(|i| i.motor)
        .collect();
    assert_eq!(varied, [1, 2, 4, 7]);
    let norms = |varied: bool| -> Vec<f64> {
        inputs
            .iter()
            .filter(|i| i.varied_in_training == varied)
            .map(|i| i.first_layer_norm)
            .collect()
    };
    // Measured: 1.35-1.81 for the varied entries, 0.026-0.028 for the constant ones.
    assert!(norms(true).iter().all(|&n| n > 1.0), "{inputs:#?}");
    assert!(norms(false).iter().all(|&n| n < 0.05), "{inputs:#?}");
}

/// A three-legged robot written here, not in assets/: a torso and three legs (two in front, one
/// behind), a hip and a knee on each, and the sidecar's tripod-less gait (the front pair in
/// antiphase, the hind leg with the left one).
fn three_legged_robot(dir: &Path) -> PathBuf {
    let legs = [("fl", 0.2, 0.16), ("fr", 0.2, -0.16), ("h", -0.22, 0.0)];
    let mut bodies = String::new();
    let (mut locks, mut motors) = (String::new(), String::new());
    for (leg, x, y) in legs {
        bodies += &format!(
            r#"<body name="{leg}_thigh" pos="{x} {y} 0">
          <joint name="{leg}_hip" range="-0.7 1.9"/>
          <geom type="capsule" size="0.022" fromto="0 0 0 0 0 -0.2" mass="0.45"/>
          <body name="{leg}_calf" pos="0 0 -0.2">
            <joint name="{leg}_knee" range="-2.5 -0.15"/>
            <geom type="capsule" size="0.016" fromto="0 0 0 0 0 -0.2" mass="0.2"/>
            <geom type="sphere" size="0.022" pos="0 0 -0.2" mass="0.05"/>
          </body>
        </body>"#
        );
        for joint in ["hip", "knee"] {
            locks += &format!(
                r#"<joint name="lock_{leg}_{joint}" joint1="{leg}_{joint}" active="false"/>"#
            );
            motors += &format!(r#"<motor name="{leg}_{joint}" joint="{leg}_{joint}"/>"#);
        }
    }
    let xml = format!(
        r#"<mujoco model="tripod">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" integrator="implicitfast"/>
  <default>
    <joint type="hinge" axis="0 1 0" damping="0.3" armature="0.01" frictionloss="0.4"/>
    <geom friction="1.0 0.02 0.005" solref="0.01 1"/>
    <motor ctrlrange="-1 1" ctrllimited="true" gear="8"/>
    <equality solref="0.005 1"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="20 20 0.1"/>
    <body name="torso" pos="0 0 0.38">
      <freejoint name="root"/>
      <geom type="box" size="0.24 0.15 0.045" mass="3.0"/>
      {bodies}
    </body>
  </worldbody>
  <contact>
    <exclude body1="torso" body2="fl_thigh"/><exclude body1="torso" body2="fr_thigh"/>
    <exclude body1="torso" body2="h_thigh"/>
  </contact>
  <equality>{locks}</equality>
  <actuator>{motors}</actuator>
  <keyframe><key name="stand" qpos="0 0 0.37 1 0 0 0 0.6 -1.2 0.6 -1.2 0.6 -1.2"/></keyframe>
</mujoco>"#
    );
    let asset = dir.join("tripod.xml");
    std::fs::write(&asset, xml).unwrap();
    std::fs::write(
        dir.join("tripod.toml"),
        r#"action_scale = 0.7
gait = [
    { hip = "fl_hip", knee = "fl_knee", phase = 0.0 },
    { hip = "fr_hip", knee = "fr_knee", phase = 0.5 },
    { hip = "h_hip", knee = "h_knee", phase = 0.0 },
]
"#,
    )
    .unwrap();
    asset
}

/// Issue 18: a robot hobble has never seen, from its MJCF and sidecar alone, goes through one
/// smoke iteration (collect, train, evaluate, the gait reference) with no code change, and the
/// model takes its sizes from it (6 motors: a 22-number state, 6 actions, 6 damage numbers).
#[test]
fn a_three_legged_robot_runs_a_smoke_iteration_from_its_mjcf_alone() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = smoke();
    config.env.asset = Some(three_legged_robot(dir.path()));
    config.run.iterations = 1;
    config.damage = crate::sim::DamageSets::from_toml(
        "train = [\"none\", \"1\"]\ntest_single = [\"5\"]\ntest_pair = [\"0,3\"]\n",
    )
    .unwrap();
    let out = dir.path().join("train");
    let summary = train(&config, &out, false, &mut |_| ControlFlow::Continue(())).unwrap();
    assert_eq!(summary.iterations, 1);
    let model = crate::model::checkpoint::load(&out.join("model.safetensors")).unwrap();
    let layout = &model.layout;
    assert_eq!(
        (layout.state_dim, layout.action_dim, layout.context_dim),
        (22, 6, 6)
    );
    let rows = read_metrics(&out.join("metrics.csv")).unwrap();
    assert_eq!(
        rows.len(),
        3,
        "one train, one unseen single, one unseen pair case"
    );
    assert!(rows.iter().all(|r| r.episode_reward.is_finite()));
    let pair = rows.iter().find(|r| r.split == "test_pair").unwrap();
    assert_eq!(pair.damage, "0:dead,3:dead");
    let references = reference::trot_rows(&config).unwrap();
    assert_eq!(references.len(), 3);

    // Damage sets that name a motor the robot lacks are refused before anything runs.
    config.damage =
        crate::sim::DamageSets::from_toml("train = [\"7\"]\ntest_single = []\ntest_pair = []\n")
            .unwrap();
    let error = train(&config, &dir.path().join("bad"), false, &mut |_| {
        ControlFlow::Continue(())
    })
    .unwrap_err();
    assert!(
        format!("{error:#}").contains("unknown motor index 7"),
        "{error:#}"
    );
}

/// The hexapod through one smoke iteration with its own damage sets (configs/hexapod-quick.toml
/// runs the full quick profile): the model takes its sizes (34 state, 12 actions, 12 damage).
#[test]
fn the_hexapod_runs_a_smoke_iteration_with_its_damage_sets() {
    let dir = tempfile::tempdir().unwrap();
    let mut config = smoke();
    config.env.asset = Some(Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/hexapod.xml"));
    config.run.iterations = 1;
    config.damage = crate::sim::DamageSets::load(&config_path("hexapod-damage_sets.toml")).unwrap();
    let out = dir.path().join("train");
    train(&config, &out, false, &mut |_| ControlFlow::Continue(())).unwrap();
    let model = crate::model::checkpoint::load(&out.join("model.safetensors")).unwrap();
    let layout = &model.layout;
    assert_eq!(
        (layout.state_dim, layout.action_dim, layout.context_dim),
        (34, 12, 12)
    );
    let rows = read_metrics(&out.join("metrics.csv")).unwrap();
    assert_eq!(rows.len(), 3);
    // The hexapod's own profile resolves (its damage file beside it, its asset under [env]).
    let quick = ExperimentConfig::load(&config_path("hexapod-quick.toml")).unwrap();
    assert_eq!(
        quick.env.asset.as_deref(),
        Some(Path::new("assets/hexapod.xml"))
    );
}
