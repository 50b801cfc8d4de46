use super::*;
use crate::sim::EnvConfig;
use crate::test_robots::{QUADRUPED_MOTORS, QUADRUPED_MOTOR_NAMES};

/// A one-legged robot: a free torso, a hip and a knee, two motors, a stand keyframe, a lock on
/// the hip. `body`, `actuators` and `extra` splice in the variations the tests need.
fn mjcf(body: &str, actuators: &str, extra: &str) -> String {
    format!(
        r#"<mujoco>
  <compiler angle="radian"/>
  <worldbody>
    <body name="torso" pos="0 0 0.4">
      <freejoint name="root"/>
      <geom type="box" size="0.1 0.1 0.03" mass="2"/>
      {body}
    </body>
  </worldbody>
  <equality><joint name="lock_hip" joint1="hip" active="false"/></equality>
  <actuator>{actuators}</actuator>
  {extra}
</mujoco>"#
    )
}

const LEG: &str = r#"<body name="thigh" pos="0.1 0 0">
        <joint name="hip" type="hinge" axis="0 1 0" range="-1 1"/>
        <geom type="capsule" size="0.02" fromto="0 0 0 0 0 -0.2" mass="0.3"/>
        <body name="calf" pos="0 0 -0.2">
          <joint name="knee" type="hinge" axis="0 1 0"/>
          <geom type="capsule" size="0.02" fromto="0 0 0 0 0 -0.2" mass="0.2"/>
        </body>
      </body>"#;
const MOTORS: &str = r#"<motor name="hip_motor" joint="hip" gear="5"/><motor name="knee_motor" joint="knee" gear="3"/>"#;
const STAND: &str = r#"<keyframe><key name="stand" qpos="0 0 0.4 1 0 0 0 0.5 -1.0"/></keyframe>"#;

fn sidecar(text: &str) -> RobotSidecar {
    RobotSidecar::parse(text, "test.toml").unwrap()
}

fn describe(xml: &str, sidecar_text: &str) -> Result<RobotDescription, RobotError> {
    let model = MjModel::from_xml_string(xml).expect("the test MJCF compiles");
    RobotDescription::from_model(&model, "test.xml", &sidecar(sidecar_text))
}

#[test]
fn the_quadrupeds_description_agrees_with_what_the_unit_tests_know_of_it() {
    let robot = RobotDescription::quadruped().unwrap();
    assert_eq!(robot.torso, "torso");
    assert_eq!(robot.motor_names(), QUADRUPED_MOTOR_NAMES.to_vec());
    assert_eq!(robot.motor_count(), QUADRUPED_MOTORS);
    assert_eq!(robot.state_dim(StateSet::Paper), 26);
    for set in [StateSet::Paper, StateSet::AngularVelocity] {
        assert_eq!(robot.state_dim(set), set.dim(QUADRUPED_MOTORS));
        assert_eq!(
            robot.state_layout(set),
            crate::test_robots::quadruped_layout_with(set)
        );
    }
    // The sidecar's trot: diagonal pairs in antiphase; its mirror swaps left and right.
    let legs: Vec<(usize, usize, f64)> = robot
        .gait
        .iter()
        .map(|l| (l.hip, l.knee, l.phase))
        .collect();
    assert_eq!(legs, [(0, 1, 0.0), (2, 3, 0.5), (4, 5, 0.5), (6, 7, 0.0)]);
    assert_eq!(robot.mirror, Some(vec![2, 3, 0, 1, 6, 7, 4, 5]));
    let ranges = robot.state_ranges();
    use crate::sim::observation as obs;
    assert_eq!(
        (ranges.position, ranges.quaternion, ranges.linear_velocity),
        (obs::POS, obs::QUAT, obs::LIN_VEL)
    );
    assert_eq!(
        (
            ranges.joint_angles,
            ranges.joint_velocities,
            ranges.angular_velocity
        ),
        (10..18, 18..26, 26..29)
    );
    // The stand pose and action scale the environment used to hard-code.
    let stand = [0.6, -1.2, 0.6, -1.2, 0.6, -1.2, 0.6, -1.2];
    for (i, motor) in robot.motors.iter().enumerate() {
        assert_eq!(motor.stand, stand[i], "{}", motor.name);
        assert_eq!(motor.action_scale, 0.7, "{}", motor.name);
        assert_eq!(motor.gear, 8.0);
        assert_eq!(motor.joint, motor.name);
        assert_eq!(motor.qpos, 7 + i);
        assert_eq!(motor.dof, 6 + i);
        assert!(
            motor.lock_constraint.is_some(),
            "{} can be locked",
            motor.name
        );
    }
    assert_eq!(robot.motors[0].range, Some((-0.7, 1.9)));
    assert_eq!(robot.motors[1].range, Some((-2.5, -0.15)));
}

#[test]
fn a_small_robot_is_read_in_actuator_order_with_its_own_sizes() {
    let robot = describe(
        &mjcf(LEG, MOTORS, STAND),
        "action_scale = { knee_motor = 0.4, hip_motor = 0.6 }",
    )
    .unwrap();
    assert_eq!(robot.motor_names(), vec!["hip_motor", "knee_motor"]);
    let hip = &robot.motors[0];
    assert_eq!(
        (hip.joint.as_str(), hip.gear, hip.stand, hip.action_scale),
        ("hip", 5.0, 0.5, 0.6)
    );
    assert_eq!(hip.range, Some((-1.0, 1.0)));
    assert!(hip.lock_constraint.is_some());
    let knee = &robot.motors[1];
    assert_eq!(
        (knee.stand, knee.action_scale, knee.range),
        (-1.0, 0.4, None)
    );
    assert_eq!(knee.lock_constraint, None, "no constraint holds the knee");
    assert_eq!(robot.state_dim(StateSet::Paper), 14);
    let layout = robot.state_layout(StateSet::AngularVelocity);
    assert_eq!(
        (layout.state_dim, layout.action_dim, layout.context_dim),
        (17, 2, 2)
    );
    layout.validate().unwrap();

    // Swapping the actuators swaps the motors, and a table keyed by name follows them.
    let swapped = r#"<motor name="knee_motor" joint="knee" gear="3"/><motor name="hip_motor" joint="hip" gear="5"/>"#;
    let robot = describe(
        &mjcf(LEG, swapped, STAND),
        "action_scale = { knee_motor = 0.4, hip_motor = 0.6 }",
    )
    .unwrap();
    assert_eq!(robot.motor_names(), vec!["knee_motor", "hip_motor"]);
    assert_eq!(robot.motors[0].action_scale, 0.4);
    assert_eq!(
        robot.motors[0].qpos, 8,
        "the knee's angle follows the hip's in qpos"
    );
}

/// The error's message, which must name `element`.
fn refused(xml: &str, sidecar_text: &str, element: &str) -> RobotError {
    let error = describe(xml, sidecar_text).expect_err("must be refused");
    let message = error.to_string();
    assert!(
        message.contains(element),
        "`{message}` should name `{element}`"
    );
    error
}

#[test]
fn an_mjcf_without_a_free_floating_torso_is_refused_by_name() {
    let fixed = mjcf(LEG, MOTORS, STAND).replace(r#"<freejoint name="root"/>"#, "");
    let stand = r#"<keyframe><key name="stand" qpos="0.5 -1.0"/></keyframe>"#;
    let fixed = fixed.replace(STAND, stand);
    assert!(matches!(
        refused(&fixed, "action_scale = 0.5", "free joint"),
        RobotError::NoFreeJoint { .. }
    ));

    // Two floating bodies: which is the torso?
    let twins = mjcf(LEG, MOTORS, STAND).replace(
        "</worldbody>",
        r#"<body name="ball" pos="1 0 0.2"><freejoint name="loose"/><geom size="0.05"/></body></worldbody>"#,
    );
    let twins = twins.replace("0.5 -1.0", "0.5 -1.0 1 0 0.2 1 0 0 0");
    let error = refused(&twins, "action_scale = 0.5", "loose");
    assert!(
        matches!(error, RobotError::SeveralFreeJoints { .. }),
        "{error}"
    );

    // A free joint below the top level never reaches the description: MuJoCo refuses it, which
    // is why the torso is always a root body.
    let nested = LEG.replace(
        r#"<joint name="knee" type="hinge" axis="0 1 0"/>"#,
        r#"<freejoint name="loose"/>"#,
    );
    let Err(error) = MjModel::from_xml_string(&mjcf(
        &nested,
        r#"<motor name="hip_motor" joint="hip"/>"#,
        "",
    )) else {
        panic!("MuJoCo refuses a nested free joint");
    };
    assert!(
        format!("{error:?}").contains("free joint can only be used on top level"),
        "{error:?}"
    );
}

#[test]
fn actuators_that_are_not_named_torque_sources_on_their_own_hinge_are_refused_by_name() {
    let scale = "action_scale = 0.5";
    assert!(matches!(
        refused(&mjcf(LEG, "", STAND), scale, "no actuators"),
        RobotError::NoActuators { .. }
    ));
    let slide = LEG.replace(
        r#"<joint name="knee" type="hinge" axis="0 1 0"/>"#,
        r#"<joint name="knee" type="slide" axis="0 0 1"/>"#,
    );
    let error = refused(&mjcf(&slide, MOTORS, STAND), scale, "knee_motor");
    assert!(
        matches!(&error, RobotError::NotAHinge { joint, kind, .. } if joint == "knee" && kind == "slide"),
        "{error}"
    );
    let ball = LEG.replace(
        r#"<joint name="knee" type="hinge" axis="0 1 0"/>"#,
        r#"<joint name="knee" type="ball"/>"#,
    );
    let error = refused(
        &mjcf(
            &ball,
            MOTORS,
            r#"<keyframe><key name="stand" qpos="0 0 0.4 1 0 0 0 0.5 1 0 0 0"/></keyframe>"#,
        ),
        scale,
        "ball",
    );
    assert!(matches!(error, RobotError::NotAHinge { .. }), "{error}");

    let unnamed = r#"<motor name="hip_motor" joint="hip"/><motor joint="knee"/>"#;
    let error = refused(&mjcf(LEG, unnamed, STAND), scale, "actuator #1");
    assert!(
        matches!(error, RobotError::UnnamedActuator { index: 1, .. }),
        "{error}"
    );

    let shared = r#"<motor name="hip_motor" joint="hip"/><motor name="hip_too" joint="hip"/><motor name="knee_motor" joint="knee"/>"#;
    let error = refused(&mjcf(LEG, shared, STAND), scale, "hip_too");
    assert!(matches!(error, RobotError::SharedJoint { .. }), "{error}");

    let passive = r#"<motor name="hip_motor" joint="hip"/>"#;
    let error = refused(&mjcf(LEG, passive, STAND), scale, "knee");
    assert!(matches!(error, RobotError::PassiveJoint { .. }), "{error}");

    let reversed =
        r#"<motor name="hip_motor" joint="hip" gear="-2"/><motor name="knee_motor" joint="knee"/>"#;
    let error = refused(&mjcf(LEG, reversed, STAND), scale, "hip_motor");
    assert!(matches!(error, RobotError::BadGear { .. }), "{error}");

    let tendon = r#"<tendon><fixed name="tie"><joint joint="hip" coef="1"/></fixed></tendon>"#;
    let on_tendon = r#"<motor name="hip_motor" joint="hip"/><motor name="knee_motor" joint="knee"/><motor name="pull" tendon="tie"/>"#;
    let error = refused(
        &mjcf(LEG, on_tendon, &format!("{tendon}{STAND}")),
        scale,
        "pull",
    );
    assert!(
        matches!(&error, RobotError::NotAJointActuator { transmission, .. } if transmission == "tendon"),
        "{error}"
    );
}

#[test]
fn a_missing_or_impossible_stand_pose_is_refused_by_name() {
    let scale = "action_scale = 0.5";
    let error = refused(&mjcf(LEG, MOTORS, ""), scale, "stand");
    assert!(
        matches!(error, RobotError::MissingKeyframe { .. }),
        "{error}"
    );
    let error = refused(
        &mjcf(LEG, MOTORS, STAND),
        "stand_keyframe = \"crouch\"\naction_scale = 0.5",
        "crouch",
    );
    assert!(
        matches!(error, RobotError::MissingKeyframe { .. }),
        "{error}"
    );
    let outside = STAND.replace("0.5 -1.0", "1.5 -1.0");
    let error = refused(&mjcf(LEG, MOTORS, &outside), scale, "hip");
    assert!(matches!(error, RobotError::BadStandPose { .. }), "{error}");
}

#[test]
fn a_sidecar_that_names_other_motors_or_bad_scales_is_refused_by_name() {
    let xml = mjcf(LEG, MOTORS, STAND);
    let error = refused(
        &xml,
        "action_scale = { hip_motor = 0.5, knee_motor = 0.5, tail = 0.5 }",
        "tail",
    );
    assert!(matches!(error, RobotError::UnknownMotor { .. }), "{error}");
    let error = refused(&xml, "action_scale = { hip_motor = 0.5 }", "knee_motor");
    assert!(matches!(error, RobotError::MissingMotor { .. }), "{error}");
    for bad in ["0.0", "-0.3", "nan", "inf"] {
        let error = refused(&xml, &format!("action_scale = {bad}"), "hip_motor");
        assert!(
            matches!(error, RobotError::BadActionScale { .. }),
            "{error}"
        );
    }
    for text in [
        "",
        "action_scale = \"wide\"",
        "action_scale = 0.5\nstance = 1",
    ] {
        let error = RobotSidecar::parse(text, "odd.toml").expect_err(text);
        assert!(matches!(error, RobotError::Sidecar { .. }), "{error}");
        assert!(error.to_string().starts_with("odd.toml: "), "{error}");
    }
}

/// The hexapod (assets/hexapod.xml + .toml): 12 motors in actuator order, a 34-number state, a
/// tripod gait and a mirror from its sidecar, and physics that stand under hobble's servo (it
/// walks in `sim::rollout`'s tests).
#[test]
fn the_hexapod_is_a_twelve_motor_robot_that_stands() {
    use crate::sim::RobotEnv;
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/hexapod.xml");
    let mut env = RobotEnv::new(EnvConfig {
        asset: Some(path),
        ..EnvConfig::default()
    })
    .unwrap();
    let robot = env.robot().clone();
    let legs = ["fl", "fr", "ml", "mr", "hl", "hr"];
    let names: Vec<String> = legs
        .iter()
        .flat_map(|leg| [format!("{leg}_hip"), format!("{leg}_knee")])
        .collect();
    assert_eq!(robot.motor_names(), names);
    assert_eq!(robot.state_dim(StateSet::Paper), 7 + 3 + 2 * 12);
    assert!(robot.motors.iter().all(|m| m.lock_constraint.is_some()));
    // The tripod: fl, mr, hl in phase, fr, ml, hr half a stride later.
    let phases: Vec<f64> = robot.gait.iter().map(|leg| leg.phase).collect();
    assert_eq!(phases, [0.0, 0.5, 0.5, 0.0, 0.0, 0.5]);
    assert_eq!(
        robot.mirror,
        Some(vec![2, 3, 0, 1, 6, 7, 4, 5, 10, 11, 8, 9])
    );

    // Measured: z 0.344 throughout, uprightness 1.0000, 0.02 m of drift.
    env.reset(0);
    for _ in 0..75 {
        let observation = env.step(&[0.0; 12]).unwrap().observation;
        let [x, y, z] = [0, 1, 2].map(|i| observation.state[i]);
        assert!(
            (0.33..0.40).contains(&z) && observation.tilt() < 0.05 && x.hypot(y) < 0.06,
            "the hexapod does not hold its stand pose: x {x:.3} y {y:.3} z {z:.3} tilt {:.4}",
            observation.tilt()
        );
    }
}

/// A sidecar's gait and mirror must name the MJCF's motors, each once, with phases in [0, 1).
#[test]
fn a_gait_or_mirror_that_names_no_motor_is_refused_by_name() {
    let base = "action_scale = 0.5\n";
    let refused = |extra: &str| {
        describe(&mjcf(LEG, MOTORS, STAND), &format!("{base}{extra}"))
            .expect_err(extra)
            .to_string()
    };
    let message = refused(r#"gait = [{ hip = "hip_motor", knee = "ankle", phase = 0.0 }]"#);
    assert!(message.contains("gait names `ankle`"), "{message}");
    let message = refused(r#"gait = [{ hip = "hip_motor", knee = "knee_motor", phase = 1.0 }]"#);
    assert!(message.contains("phase 1"), "{message}");
    let message = refused(r#"gait = [{ hip = "hip_motor", knee = "hip_motor", phase = 0.0 }]"#);
    assert!(message.contains("more than one leg"), "{message}");
    let message = refused(r#"mirror = [["hip_motor", "tail"]]"#);
    assert!(message.contains("mirror names `tail`"), "{message}");
    let message = refused(r#"mirror = [["hip_motor", "knee_motor"], ["knee_motor", "hip_motor"]]"#);
    assert!(message.contains("more than one pair"), "{message}");
    let robot = describe(
        &mjcf(LEG, MOTORS, STAND),
        &format!(
            "{base}gait = [{{ hip = \"hip_motor\", knee = \"knee_motor\", phase = 0.25 }}]\n\
             mirror = [[\"hip_motor\", \"knee_motor\"]]"
        ),
    )
    .unwrap();
    assert_eq!(
        robot.gait[0],
        GaitLeg {
            hip: 0,
            knee: 1,
            phase: 0.25
        }
    );
    assert_eq!(robot.mirror, Some(vec![1, 0]));
    assert!(describe(&mjcf(LEG, MOTORS, STAND), base)
        .unwrap()
        .gait
        .is_empty());
}
