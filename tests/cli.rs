//! The `hobble` binary as a user runs it: files written, keys present, bad input refused clearly.

use std::process::Command;

fn hobble() -> Command {
    Command::new(env!("CARGO_BIN_EXE_hobble"))
}

#[test]
fn rollout_writes_trajectory_and_summary() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    let status = hobble()
        .args([
            "rollout",
            "--controller",
            "gait",
            "--damage",
            "none",
            "--steps",
            "100",
            "--seed",
            "3",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        status.status.success(),
        "{}",
        String::from_utf8_lossy(&status.stderr)
    );
    let csv = std::fs::read_to_string(out.join("trajectory.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("t,x,y,z,reward"));
    assert_eq!(lines.count(), 101);
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    for key in [
        "distance_x",
        "lateral_drift",
        "total_reward",
        "fell",
        "steps",
    ] {
        assert!(summary.get(key).is_some(), "summary.json lacks {key}");
    }
    assert_eq!(summary["steps"], 100);
    assert!(
        summary["distance_x"].as_f64().unwrap() > 1.0,
        "the healthy gait should walk: {summary}"
    );
}

#[test]
fn figure1_draws_all_nine_cases() {
    let dir = tempfile::tempdir().unwrap();
    let output = hobble()
        .args(["figure1", "--steps", "50", "--out"])
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let png = std::fs::read(dir.path().join("figure1.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let summaries: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summaries.json")).unwrap())
            .unwrap();
    assert_eq!(summaries.len(), 9);
    assert_eq!(summaries[0]["damage"], "none");
    assert_eq!(summaries[8]["damage"], "7:dead");
}

#[test]
fn bad_input_is_refused_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&[&str], &str); 4] = [
        (&["rollout", "--damage", "11"], "unknown motor index 11"),
        (
            &["rollout", "--damage", "2:melted"],
            "unknown fault mode `melted`",
        ),
        (
            &["rollout", "--asset", "/no/such/robot.xml"],
            "/no/such/robot.xml does not exist",
        ),
        (
            &["rollout", "--env-config", "/no/such/env.toml"],
            "reading /no/such/env.toml",
        ),
    ];
    for (args, expected) in cases {
        let output = hobble()
            .args(args)
            .arg("--out")
            .arg(dir.path())
            .output()
            .unwrap();
        assert!(!output.status.success(), "{args:?} should fail");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(
            stderr.contains(expected),
            "{args:?}: expected `{expected}` in:\n{stderr}"
        );
        assert!(!stderr.contains("panicked"), "{args:?} panicked:\n{stderr}");
    }
    let config = dir.path().join("env.toml");
    std::fs::write(&config, "frame_skp = 3\n").unwrap();
    let output = hobble()
        .args(["rollout", "--env-config"])
        .arg(&config)
        .arg("--out")
        .arg(dir.path())
        .output()
        .unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("frame_skp"));
}

#[test]
fn evaluate_measures_each_episode_writes_its_files_and_report_redraws_them() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("eval");
    // The shipped model on the healthy robot and one unseen dead motor, 4 s, 2 seeds: the trot
    // runs beside it on the same cases.
    let checkpoint = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/models/quadruped-pe.safetensors"
    );
    let damage_sets = concat!(env!("CARGO_MANIFEST_DIR"), "/configs/damage_sets.toml");
    let output = hobble()
        .args([
            "evaluate",
            "--checkpoint",
            checkpoint,
            "--damage-sets",
            damage_sets,
            "--damage",
            "none;6",
            "--seeds",
            "2",
            "--seconds",
            "4",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        stdout.contains("| mpc | none | train |")
            && stdout.contains("| gait | 6:dead | test_single |"),
        "{stdout}"
    );
    let episodes = std::fs::read_to_string(out.join("episodes.csv")).unwrap();
    let header = episodes.lines().next().unwrap();
    for column in [
        "falls",
        "falls_per_minute",
        "time_to_first_fall_s",
        "distance_before_first_fall_m",
        "distance_total_m",
        "mean_speed_m_s",
        "heading_drift_deg",
        "lateral_drift_m",
        "clamped_actions",
    ] {
        assert!(
            header.split(',').any(|c| c == column),
            "episodes.csv lacks {column}: {header}"
        );
    }
    assert_eq!(
        episodes.lines().count(),
        1 + 2 * 2 * 2,
        "controllers x cases x seeds"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let cases = summary["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 4);
    let healthy_trot = cases
        .iter()
        .find(|c| c["controller"] == "gait" && c["damage"] == "none")
        .unwrap();
    // The trot walks ~0.48 m/s and never falls when healthy (60 s episodes: 29 m).
    assert_eq!(healthy_trot["episodes_without_fall"], 2);
    assert!(
        healthy_trot["distance_before_first_fall_m"]["mean"]
            .as_f64()
            .unwrap()
            > 1.4,
        "{healthy_trot}"
    );
    assert_eq!(&std::fs::read(out.join("paths.png")).unwrap()[1..4], b"PNG");

    // `hobble report` redraws the table and the paths from the written files alone.
    std::fs::remove_file(out.join("paths.png")).unwrap();
    std::fs::remove_file(out.join("table.md")).unwrap();
    let report = hobble().arg("report").arg(&out).output().unwrap();
    assert!(
        report.status.success(),
        "{}",
        String::from_utf8_lossy(&report.stderr)
    );
    assert!(std::fs::read_to_string(out.join("table.md"))
        .unwrap()
        .contains("| gait | 6:dead |"));
    assert_eq!(&std::fs::read(out.join("paths.png")).unwrap()[1..4], b"PNG");

    // Bad input: an unknown split, an mpc run without a model.
    let output = hobble()
        .args([
            "evaluate",
            "--controller",
            "gait",
            "--splits",
            "holdout",
            "--damage-sets",
            damage_sets,
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        !output.status.success()
            && String::from_utf8_lossy(&output.stderr).contains("unknown split `holdout`")
    );
    let output = hobble()
        .args(["evaluate", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        !output.status.success()
            && String::from_utf8_lossy(&output.stderr)
                .contains("exactly one of `checkpoint` and `run`")
    );
}

#[test]
fn evaluate_with_the_estimated_damage_names_a_training_damage_and_records_when() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("identify");
    let checkpoint = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/assets/models/quadruped-pe.safetensors"
    );
    let output = hobble()
        .args([
            "evaluate",
            "--checkpoint",
            checkpoint,
            "--damage",
            "2;none",
            "--seeds",
            "1",
            "--seconds",
            "3",
            "--no-gait",
            "--damage-source",
            "estimated",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["spec"]["damage_source"], "estimated");
    let episodes = summary["episodes"].as_array().unwrap();
    let by_damage =
        |d: &str| episodes.iter().find(|e| e["damage"] == d).unwrap()["identification"].clone();
    // Motor 2 dead is a training damage: named within 1 s (0.28 s measured in 20 s episodes).
    let dead = by_damage("2:dead");
    assert!(
        dead["correct_after_s"].as_f64().is_some_and(|t| t <= 1.0),
        "{dead}"
    );
    assert_eq!(dead["final_estimate"], "2:dead");
    // Healthy: no false alarm.
    let healthy = by_damage("none");
    assert_eq!(healthy["changes"], 0, "{healthy}");
    assert_eq!(healthy["final_estimate"], "none");
    // A fault mid-episode: healthy first (no false alarm), then named within 1 s of the fault.
    let out = dir.path().join("fault");
    let output = hobble()
        .args([
            "evaluate",
            "--checkpoint",
            checkpoint,
            "--damage",
            "2",
            "--seeds",
            "1",
            "--seconds",
            "4",
            "--no-gait",
            "--damage-source",
            "estimated",
            "--fault-after",
            "1,2",
            "--out",
        ])
        .arg(&out)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let id = &summary["episodes"][0]["identification"];
    let fault_at = id["fault_at_s"].as_f64().unwrap();
    assert!((1.0..=2.0).contains(&fault_at), "{id}");
    assert_eq!(id["false_alarms"], 0, "{id}");
    // With the shipped model (seed 1): the right motor 0.48 s after the fault, the exact vector
    // (dead, after weak=0.3 first) 1.04 s after it.
    assert!(
        id["motors_correct_after_s"]
            .as_f64()
            .is_some_and(|t| t > 0.0 && t <= 1.0),
        "{id}"
    );
    assert!(
        id["correct_after_s"]
            .as_f64()
            .is_some_and(|t| t > 0.0 && t <= 1.5),
        "{id}"
    );
    let output = hobble()
        .args([
            "evaluate",
            "--checkpoint",
            checkpoint,
            "--seconds",
            "4",
            "--fault-after",
            "3,5",
            "--out",
        ])
        .arg(dir.path().join("y"))
        .output()
        .unwrap();
    assert!(
        !output.status.success()
            && String::from_utf8_lossy(&output.stderr).contains("fault_after_s"),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    // The estimator needs the ensemble it scores with: a run folder alone is refused.
    let output = hobble()
        .args([
            "evaluate",
            "--run",
            "runs/none",
            "--damage-source",
            "estimated",
            "--out",
        ])
        .arg(dir.path().join("x"))
        .output()
        .unwrap();
    assert!(
        !output.status.success()
            && String::from_utf8_lossy(&output.stderr).contains("needs a `checkpoint`"),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
}

#[test]
fn robot_prints_the_quadruped_and_names_the_element_of_an_mjcf_it_cannot_drive() {
    let output = hobble().arg("robot").output().unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(stdout.contains("motors: 8"), "{stdout}");
    assert!(stdout.contains("state: 26 numbers"), "{stdout}");
    assert!(stdout.contains("model input 40"), "{stdout}");
    // The motor table's rows: an index, then the name.
    let rows: Vec<&str> = stdout
        .lines()
        .filter(|l| l.trim_start().starts_with(char::is_numeric) && l.contains("_hip "))
        .collect();
    assert_eq!(rows.len(), 4, "{stdout}");
    assert!(
        stdout.contains("gait (hip + knee at phase, cycles): fl_hip + fl_knee at 0;"),
        "{stdout}"
    );

    // A robot whose actuator drives a slide joint: refused, naming actuator and joint.
    let dir = tempfile::tempdir().unwrap();
    let mjcf = dir.path().join("slider.xml");
    std::fs::write(
        &mjcf,
        "<mujoco><worldbody><body name='torso'><freejoint/><geom size='0.1'/>\
         <body name='leg'><joint name='piston' type='slide'/><geom size='0.05'/></body>\
         </body></worldbody><actuator><motor name='push' joint='piston'/></actuator></mujoco>",
    )
    .unwrap();
    std::fs::write(dir.path().join("slider.toml"), "action_scale = 0.5\n").unwrap();
    let output = hobble().arg("robot").arg(&mjcf).output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(
        stderr.contains("actuator `push` drives joint `piston`, a slide joint"),
        "{stderr}"
    );
    assert!(!stderr.contains("panicked"), "{stderr}");

    // No sidecar beside it: the missing file is named.
    std::fs::remove_file(dir.path().join("slider.toml")).unwrap();
    let output = hobble().arg("robot").arg(&mjcf).output().unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(stderr.contains("slider.toml: cannot read it"), "{stderr}");
}

/// The hexapod through the binary: `hobble robot` reads its 12 motors, tripod gait and mirror,
/// and `hobble evaluate --asset` walks it with its gait; a motor it lacks is refused by number.
#[test]
fn the_hexapod_is_described_and_evaluated_from_its_asset() {
    let output = hobble()
        .args(["robot", "assets/hexapod.xml"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&output.stdout);
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    assert!(stdout.contains("motors: 12"), "{stdout}");
    assert!(stdout.contains("state: 34 numbers"), "{stdout}");
    assert!(stdout.contains("mr_hip + mr_knee at 0;"), "{stdout}");
    assert!(stdout.contains("ml_hip <-> mr_hip"), "{stdout}");

    let dir = tempfile::tempdir().unwrap();
    let evaluate = |damage: &str, out: &str| {
        hobble()
            .args([
                "evaluate",
                "--asset",
                "assets/hexapod.xml",
                "--controller",
                "gait",
            ])
            .args([
                "--no-gait",
                "--damage",
                damage,
                "--seeds",
                "1",
                "--seconds",
                "4",
            ])
            .arg("--out")
            .arg(dir.path().join(out))
            .output()
            .unwrap()
    };
    let output = evaluate("none;11", "gait");
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("gait/summary.json")).unwrap(),
    )
    .unwrap();
    let healthy = summary["cases"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["controller"] == "gait" && c["damage"] == "none")
        .expect("the healthy case");
    // Measured: 0.52 m/s, no falls (20 s episodes, 5 seeds: 10.42 +- 0.02 m).
    let distance = healthy["distance_before_first_fall_m"]["mean"]
        .as_f64()
        .unwrap();
    assert!(
        distance > 1.6,
        "the hexapod's tripod walked {distance} m in 4 s"
    );
    assert_eq!(healthy["episodes_without_fall"], 1, "{healthy}");
    assert_eq!(
        healthy["split"], "custom",
        "not labelled by the quadruped's sets"
    );

    let output = evaluate("12", "bad");
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(!output.status.success());
    assert!(stderr.contains("unknown motor index 12"), "{stderr}");
    assert!(!stderr.contains("panicked"), "{stderr}");
}
