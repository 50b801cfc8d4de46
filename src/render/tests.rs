use super::*;
use crate::sim::{EnvConfig, Gait, Policy, RobotEnv};
use crate::test_robots::QUADRUPED_MOTORS;

/// `seconds` of the trot from a reset, one pose per control step (both ends).
fn trot_poses(seconds: f64, health: Vec<f64>) -> Vec<RobotPose> {
    gait_poses(EnvConfig::default(), seconds, health)
}

/// `seconds` of `config`'s robot's open-loop gait from a reset, one pose per control step.
fn gait_poses(config: EnvConfig, seconds: f64, health: Vec<f64>) -> Vec<RobotPose> {
    let mut env = RobotEnv::new(config).unwrap();
    let mut observation = env.reset(3);
    let mut gait = Gait::for_env(&env).unwrap();
    let steps = (seconds / env.control_period()).round() as u64;
    let mut poses = Vec::new();
    for step in 0..=steps {
        let (qpos, qvel) = env.physics_state();
        poses.push(RobotPose {
            t: step as f64 * env.control_period(),
            qpos,
            health: health.clone(),
            velocity: [qvel[0], qvel[1], qvel[2]],
        });
        observation = env.step(&gait.act(&observation, step)).unwrap().observation;
    }
    poses
}

/// `clip` into the video file `path` (its type by the extension); the frame count.
fn render_to_file(
    path: &std::path::Path,
    clip: &Clip,
    timing: Timing,
    scene: &mut SceneRenderer,
) -> usize {
    let (width, height) = scene.size();
    let mut sink = open_video(path, width, height, timing.fps).unwrap();
    let frames = render_clips(std::slice::from_ref(clip), timing, scene, sink.as_mut()).unwrap();
    sink.finish().unwrap();
    frames
}

fn differing_pixels(a: &Image, b: &Image) -> usize {
    a.rgb
        .chunks(3)
        .zip(b.rgb.chunks(3))
        .filter(|(p, q)| p.iter().zip(q.iter()).any(|(x, y)| x.abs_diff(*y) > 24))
        .count()
}

#[test]
fn two_seconds_render_to_a_gif_of_every_control_step_with_the_robot_in_view() {
    let (width, height) = (160, 120);
    let mut scene = SceneRenderer::new(None, width, height, CameraView::default()).unwrap();
    let clip = Clip {
        title: "gait".into(),
        poses: trot_poses(2.0, vec![1.0; QUADRUPED_MOTORS]),
    };
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("walk.gif");
    let timing = Timing {
        fps: 25.0,
        from_s: 0.0,
        for_s: None,
    };
    let frames = render_to_file(&path, &clip, timing, &mut scene);
    assert_eq!(frames, 51, "0 to 2 s at 25 fps, both ends");
    assert!(!path.with_extension("gif.part").exists());

    let mut options = gif::DecodeOptions::new();
    options.set_color_output(gif::ColorOutput::RGBA);
    let mut decoder = options
        .read_info(std::fs::File::open(&path).unwrap())
        .unwrap();
    assert_eq!(
        (decoder.width(), decoder.height()),
        (width as u16, height as u16)
    );
    let mut decoded = 0;
    while let Some(frame) = decoder.read_next_frame().unwrap() {
        assert_eq!(frame.delay, 4, "1/25 s in GIF's hundredths");
        decoded += 1;
    }
    assert_eq!(decoded, 51);

    // The robot is in the picture: the same view with the robot sunk under the floor (the
    // camera looks at a fixed height, so it does not move) differs in a good share of pixels.
    let pose = &clip.poses[25];
    let with_robot = scene.render(pose).unwrap();
    let mut sunk = pose.clone();
    sunk.qpos[2] -= 5.0;
    let without = scene.render(&sunk).unwrap();
    let share = differing_pixels(&with_robot, &without) as f64 / (width * height) as f64;
    assert!(
        share > 0.03,
        "the robot covers {:.1}% of the picture",
        100.0 * share
    );
}

/// Pixels that are red in `broken`'s picture and not in `healthy`'s.
fn reddened_pixels(scene: &mut SceneRenderer, healthy: &RobotPose, broken: &RobotPose) -> usize {
    let (a, b) = (
        scene.render(healthy).unwrap(),
        scene.render(broken).unwrap(),
    );
    a.rgb
        .chunks(3)
        .zip(b.rgb.chunks(3))
        .filter(|(p, q)| p != q && q[0] as i32 > q[1] as i32 + 60 && q[0] as i32 > q[2] as i32 + 60)
        .count()
}

#[test]
fn a_broken_motor_s_link_turns_red() {
    let mut scene = SceneRenderer::new(None, 320, 240, CameraView::default()).unwrap();
    let healthy = trot_poses(0.4, vec![1.0; QUADRUPED_MOTORS]).pop().unwrap();
    let mut broken = healthy.clone();
    broken.health[2] = 0.0; // fr_hip: its thigh
    let reddened = reddened_pixels(&mut scene, &healthy, &broken);
    assert!(reddened > 100, "{reddened} pixels turned red");
}

/// The hexapod's own links, red where its motor broke, and its own top view in the caption.
#[test]
fn the_hexapod_renders_with_its_own_links_and_top_view() {
    let asset = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/hexapod.xml");
    let mut scene = SceneRenderer::new(Some(&asset), 320, 240, CameraView::default()).unwrap();
    let links = scene.links().clone();
    assert_eq!(links.motor_count(), 12);
    assert_eq!(links.motor_names()[..2], ["fl_hip", "fl_knee"]);
    let config = EnvConfig {
        asset: Some(asset.clone()),
        ..EnvConfig::default()
    };
    let healthy = gait_poses(config, 0.4, vec![1.0; 12]).pop().unwrap();
    assert_eq!(
        scene.qpos_of_observation(&vec![0.0; 34]).len(),
        healthy.qpos.len()
    );
    let mut broken = healthy.clone();
    broken.health[6] = 0.0; // mr_hip, the right middle hip (the camera is on the right): its thigh
    let reddened = reddened_pixels(&mut scene, &healthy, &broken);
    assert!(reddened > 50, "{reddened} pixels turned red");
    // The caption's top view: three legs a side, every dot clear of the others, the left
    // side's hips above the right side's.
    let view = caption::top_view_layout(&links.top_view(), 10.0);
    assert_eq!(view.dots.len(), 12);
    for (i, a) in view.dots.iter().enumerate() {
        for b in &view.dots[..i] {
            assert!(
                f64::from(a.0 - b.0).hypot(f64::from(a.1 - b.1)) >= 12.0,
                "{view:?}"
            );
        }
    }
    let names = links.motor_names();
    let hip_y = |name: &str| view.dots[names.iter().position(|n| *n == name).unwrap()].1;
    assert!(hip_y("fl_hip") < 0 && hip_y("fr_hip") > 0, "{view:?}");
    // A caption drawn for the hexapod changes the picture and names its broken motor.
    let picture = scene.render(&broken).unwrap();
    let mut captioned = picture.clone();
    caption::draw(&mut captioned, "hexapod", &broken, &links);
    assert!(differing_pixels(&picture, &captioned) > 500);
    assert_eq!(
        caption::damage_words(&broken.health, &names),
        format!("broken: {}", names[6])
    );
}

#[test]
fn frames_span_the_longest_clip_and_hold_the_last_pose() {
    let pose = |t: f64| RobotPose {
        t,
        qpos: vec![t; 15],
        health: vec![1.0; QUADRUPED_MOTORS],
        velocity: [0.0; 3],
    };
    let short = Clip {
        title: "a".into(),
        poses: (0..=10).map(|i| pose(i as f64 * 0.04)).collect(),
    };
    let long = Clip {
        title: "b".into(),
        poses: (0..=50).map(|i| pose(i as f64 * 0.04)).collect(),
    };
    let timing = Timing {
        fps: 10.0,
        from_s: 0.5,
        for_s: None,
    };
    let times = frame_times(&[short.clone(), long], timing);
    assert_eq!(times.len(), 16, "0.5 to 2.0 s at 10 fps");
    assert_eq!(short.pose_at(1.7).unwrap().t, 0.4);
    assert!((short.pose_at(0.21).unwrap().t - 0.2).abs() < 1e-12);
    assert_eq!(grid_of(9), (3, 3));
    assert_eq!(grid_of(2), (2, 1));
    assert_eq!(grid_of(5), (3, 2));
}

#[test]
fn a_recording_s_states_become_poses_with_their_damage_and_sim_time() {
    use crate::bus::codec::{state_message, StateMeta};
    use crate::bus::Stamper;
    use crate::record::McapRecorder;
    use prost::Message;

    let scene = SceneRenderer::new(None, 64, 48, CameraView::default()).unwrap();
    let mut env = RobotEnv::new(EnvConfig::default()).unwrap();
    let mut observation = env.reset(5);
    let mut gait = Gait::for_env(&env).unwrap();
    let mut recorder = McapRecorder::new(std::io::Cursor::new(Vec::new())).unwrap();
    let mut stamper = Stamper::new("sim-r0");
    let mut expected_qpos = Vec::new();
    for step in 0..20u64 {
        if step == 10 {
            env.set_damage("2:dead".parse().unwrap()).unwrap();
            observation = env.observe();
        }
        expected_qpos.push(env.physics_state().0);
        let meta = StateMeta {
            sim_time_s: 7.0 + step as f64 * 0.04,
            episode: 1,
            episode_step: step,
            fallen: false,
        };
        let mut message = state_message(stamper.header(), "r0", &observation, meta);
        recorder
            .record("hobble/r0/state", &message.encode_to_vec(), step)
            .unwrap();
        if step == 19 {
            // Decodes as a State but fails its checks: counted by the source, not drawn.
            message.position[0] = f64::NAN;
            recorder
                .record("hobble/r0/state", &message.encode_to_vec(), step + 1)
                .unwrap();
        }
        observation = env.step(&gait.act(&observation, step)).unwrap().observation;
    }
    let (_, out) = recorder.finish().unwrap();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    std::fs::write(&path, out.into_inner()).unwrap();

    let (clips, refused) =
        sources::mcap_clips(&path, None, &|s| scene.qpos_of_observation(s)).unwrap();
    assert_eq!((clips.len(), refused), (1, 1));
    let clip = &clips[0];
    assert_eq!((clip.title.as_str(), clip.poses.len()), ("r0", 20));
    assert!((clip.poses[19].t - 0.76).abs() < 1e-9, "sim time from 0");
    for (pose, qpos) in clip.poses.iter().zip(&expected_qpos) {
        let worst = pose
            .qpos
            .iter()
            .zip(qpos)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        assert!(worst < 1e-12, "qpos rebuilt from the state: off by {worst}");
    }
    assert_eq!(clip.poses[9].health[2], 1.0);
    assert_eq!(clip.poses[10].health[2], 0.0);
    assert!(sources::mcap_clips(&path, Some("r9"), &|s| s.to_vec()).is_err());
}

#[test]
fn a_hostile_physics_file_is_refused_with_its_row_and_column() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("physics.csv");
    let header = "controller,damage,seed,t,qpos0,qpos1,qpos2,qpos3,qpos4,qpos5,qpos6";
    std::fs::write(&path, format!("{header}\ngait,none,0,0,0,0,0.3,1,0,0,0\n")).unwrap();
    assert_eq!(
        sources::physics_clips(&path, &Default::default(), 8).unwrap()[0].poses[0].health,
        [1.0; QUADRUPED_MOTORS],
        "no health columns: the case's damage"
    );
    std::fs::write(
        &path,
        format!("{header}\ngait,none,0,0,0,NaN,0.3,1,0,0,0\n"),
    )
    .unwrap();
    let error = format!(
        "{:#}",
        sources::physics_clips(&path, &Default::default(), 8).unwrap_err()
    );
    assert!(error.contains("row 2, column qpos1"), "{error}");
    std::fs::write(
        &path,
        format!("{header}\ngait,9:dead,0,0,0,0,0.3,1,0,0,0\n"),
    )
    .unwrap();
    assert!(sources::physics_clips(&path, &Default::default(), 8).is_err());
    // A file with the quadruped's 8 health columns is not the hexapod's.
    std::fs::write(
        &path,
        format!(
            "{header},{}\ngait,none,0,0,0,0,0.3,1,0,0,0,1,1,1,1,1,1,1,1\n",
            (0..8)
                .map(|i| format!("health{i}"))
                .collect::<Vec<_>>()
                .join(",")
        ),
    )
    .unwrap();
    assert_eq!(
        sources::physics_clips(&path, &Default::default(), 8).unwrap()[0].poses[0].health,
        [1.0; QUADRUPED_MOTORS]
    );
    let error = format!(
        "{:#}",
        sources::physics_clips(&path, &Default::default(), 12).unwrap_err()
    );
    assert!(
        error.contains("8 health columns") && error.contains("12 motors"),
        "{error}"
    );
    std::fs::write(&path, "controller,damage,seed,t\n").unwrap();
    let error = format!(
        "{:#}",
        sources::physics_clips(&path, &Default::default(), 8).unwrap_err()
    );
    assert!(error.contains("--full-state"), "{error}");
    let filter = sources::EpisodeFilter {
        seed: Some(4),
        ..Default::default()
    };
    std::fs::write(&path, format!("{header}\ngait,none,0,0,0,0,0.3,1,0,0,0\n")).unwrap();
    assert!(
        sources::physics_clips(&path, &filter, 8).is_err(),
        "no seed 4"
    );
}

/// ffprobe's codec, size and decoded frame count of a video file's first stream.
fn probe_video(path: &std::path::Path) -> (String, usize, usize, usize) {
    let out = std::process::Command::new("ffprobe")
        .args(["-v", "error", "-select_streams", "v:0", "-count_frames"])
        .args([
            "-show_entries",
            "stream=codec_name,width,height,nb_read_frames",
        ])
        .args(["-of", "csv=p=0"])
        .arg(path)
        .output()
        .expect("running ffprobe (Debian: apt-get install ffmpeg; deploy/test does)");
    assert!(out.status.success(), "ffprobe: {out:?}");
    let text = String::from_utf8(out.stdout).unwrap();
    let fields: Vec<&str> = text.trim().split(',').collect();
    assert_eq!(fields.len(), 4, "ffprobe said `{text}`");
    let number = |i: usize| fields[i].parse::<usize>().unwrap();
    (fields[0].to_string(), number(1), number(2), number(3))
}

#[test]
fn one_second_renders_to_mp4_and_webm_through_ffmpeg_with_every_frame() {
    assert!(
        video::ffmpeg_available(),
        "ffmpeg is not on the PATH (Debian: apt-get install ffmpeg; deploy/test does)"
    );
    // An odd width: yuv420p needs even sizes, and the sink pads by a pixel.
    let (width, height) = (161, 120);
    let mut scene = SceneRenderer::new(None, width, height, CameraView::default()).unwrap();
    let clip = Clip {
        title: "gait".into(),
        poses: trot_poses(1.0, vec![1.0; QUADRUPED_MOTORS]),
    };
    let timing = Timing {
        fps: 25.0,
        from_s: 0.0,
        for_s: None,
    };
    let dir = tempfile::tempdir().unwrap();
    for (file, codec) in [("walk.mp4", "h264"), ("walk.webm", "vp9")] {
        let path = dir.path().join(file);
        let frames = render_to_file(&path, &clip, timing, &mut scene);
        assert_eq!(frames, 26, "0 to 1 s at 25 fps, both ends");
        assert_eq!(
            probe_video(&path),
            (codec.to_string(), width + 1, height, 26),
            "{file}"
        );
    }
}
