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
        .args(["rollout", "--controller", "gait", "--damage", "none", "--steps", "100", "--seed", "3", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    assert!(status.status.success(), "{}", String::from_utf8_lossy(&status.stderr));
    let csv = std::fs::read_to_string(out.join("trajectory.csv")).unwrap();
    let mut lines = csv.lines();
    assert_eq!(lines.next(), Some("t,x,y,z,reward"));
    assert_eq!(lines.count(), 101);
    let summary: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    for key in ["distance_x", "lateral_drift", "total_reward", "fell", "steps"] {
        assert!(summary.get(key).is_some(), "summary.json lacks {key}");
    }
    assert_eq!(summary["steps"], 100);
    assert!(summary["distance_x"].as_f64().unwrap() > 1.0, "the healthy gait should walk: {summary}");
}

#[test]
fn figure1_draws_all_nine_cases() {
    let dir = tempfile::tempdir().unwrap();
    let output = hobble().args(["figure1", "--steps", "50", "--out"]).arg(dir.path()).output().unwrap();
    assert!(output.status.success(), "{}", String::from_utf8_lossy(&output.stderr));
    let png = std::fs::read(dir.path().join("figure1.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let summaries: Vec<serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("summaries.json")).unwrap()).unwrap();
    assert_eq!(summaries.len(), 9);
    assert_eq!(summaries[0]["damage"], "none");
    assert_eq!(summaries[8]["damage"], "7:dead");
}

#[test]
fn bad_input_is_refused_with_a_clear_message() {
    let dir = tempfile::tempdir().unwrap();
    let cases: [(&[&str], &str); 4] = [
        (&["rollout", "--damage", "11"], "unknown motor index 11"),
        (&["rollout", "--damage", "2:melted"], "unknown fault mode `melted`"),
        (&["rollout", "--asset", "/no/such/robot.xml"], "/no/such/robot.xml does not exist"),
        (&["rollout", "--env-config", "/no/such/env.toml"], "reading /no/such/env.toml"),
    ];
    for (args, expected) in cases {
        let output = hobble().args(args).arg("--out").arg(dir.path()).output().unwrap();
        assert!(!output.status.success(), "{args:?} should fail");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(stderr.contains(expected), "{args:?}: expected `{expected}` in:\n{stderr}");
        assert!(!stderr.contains("panicked"), "{args:?} panicked:\n{stderr}");
    }
    let config = dir.path().join("env.toml");
    std::fs::write(&config, "frame_skp = 3\n").unwrap();
    let output = hobble().args(["rollout", "--env-config"]).arg(&config).arg("--out").arg(dir.path()).output().unwrap();
    assert!(!output.status.success());
    assert!(String::from_utf8_lossy(&output.stderr).contains("frame_skp"));
}
