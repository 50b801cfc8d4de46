//! `hobble bench fuzz`: every message a service takes from the bus, mutated and random, through
//! the same decode-and-check path the service runs. Any panic is a failure (each input runs under
//! `catch_unwind`); the report counts, per message type, how many inputs were accepted and why the
//! others were refused, so that it shows the checks past decoding were reached.
//!
//! Inputs come from a seeded generator (reproducible; no new dependency):
//! - random bytes of random length;
//! - valid encodings with bytes flipped, inserted, deleted, truncated or spliced;
//! - valid messages with one field replaced by a hostile value (NaN, infinities, huge, negative,
//!   empty, too long, another robot's id, an unknown motor or mode, an invalid quaternion) and
//!   re-encoded: these decode, and test the checks themselves;
//! - ModelUpdates whose checkpoint bytes are garbage or a mutated real checkpoint.
//!
//! Every message is sized for one robot (the shipped quadruped unless `--asset` names another):
//! its motor count, state layout and RobotSpec.

use std::collections::BTreeMap;
use std::panic::AssertUnwindSafe;
use std::rc::Rc;

use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::robot::BenchRobot;
use crate::bus::codec::{
    commands_of, damage_estimate_message, damage_of, estimated_damage_of, fault_of, observation_of,
    reward_spec_of, robot_spec_message, robot_spec_of, state_message, transition_of, BusError,
    EstimateMeta, StateMeta,
};
use crate::bus::{decode, proto, Stamper};
use crate::identify::DamageEstimate;
use crate::model::{checkpoint, DynamicsModel, ModelConfig, StateLayout};
use crate::plan::PlannerConfig;
use crate::services::planner::{model_of_update, update_is_newer};
use crate::sim::{Observation, StateSet};

/// What happened to the inputs of one message type.
#[derive(Debug, Clone, Default, Serialize)]
pub struct TypeReport {
    pub inputs: u64,
    pub accepted: u64,
    /// Refusals by reason (`BusError::reason`).
    pub refused: BTreeMap<String, u64>,
    /// Inputs that made the handler panic (must be 0).
    pub panics: u64,
}

#[derive(Debug, Clone, Serialize)]
pub struct FuzzReport {
    /// The robot the messages were sized for (its MJCF).
    pub robot: String,
    pub motors: usize,
    pub seed: u64,
    pub inputs_per_type: u64,
    pub types: BTreeMap<String, TypeReport>,
    pub seconds: f64,
}

impl FuzzReport {
    pub fn panics(&self) -> u64 {
        self.types.values().map(|t| t.panics).sum()
    }
}

/// A bus message type: valid examples, and the handler a service runs on its bytes.
struct Target {
    name: &'static str,
    examples: Vec<Vec<u8>>,
    /// Field-level mutations: a valid message with one field made hostile, encoded.
    hostile: Generator,
    handle: Handler,
}

/// The decode-and-check path a service runs on a payload.
type Handler = Box<dyn Fn(&[u8]) -> Result<(), BusError>>;

/// Makes one hostile encoding.
type Generator = Box<dyn Fn(&mut ChaCha8Rng) -> Vec<u8>>;

fn hostile_f64(rng: &mut ChaCha8Rng) -> f64 {
    const VALUES: [f64; 9] = [
        f64::NAN,
        f64::INFINITY,
        f64::NEG_INFINITY,
        1e308,
        -1e308,
        -1.0,
        2.0,
        0.0,
        f64::MIN_POSITIVE,
    ];
    VALUES[rng.gen_range(0..VALUES.len())]
}

fn hostile_len(rng: &mut ChaCha8Rng, values: &mut Vec<f64>) {
    match rng.gen_range(0..4) {
        0 => values.clear(),
        1 => values.truncate(rng.gen_range(0..values.len().max(1))),
        2 => values.extend((0..rng.gen_range(1..40)).map(|_| rng.gen::<f64>())),
        _ => {
            if !values.is_empty() {
                let i = rng.gen_range(0..values.len());
                values[i] = hostile_f64(rng);
            }
        }
    }
}

fn header(stamper: &mut Stamper, rng: &mut ChaCha8Rng) -> Option<proto::Header> {
    let mut header = stamper.header();
    match rng.gen_range(0..6) {
        0 => return None,
        1 => header.schema_version = rng.gen(),
        2 => header.sequence = u64::MAX,
        _ => {}
    }
    Some(header)
}

fn observation(robot: &BenchRobot) -> Observation {
    let ranges = robot.description.state_ranges();
    let mut observation = Observation {
        state: vec![0.0; robot.description.state_dim(StateSet::Paper)],
        damage: vec![1.0; robot.motors()],
        angular_velocity: Some([0.1, -0.2, 0.05]),
    };
    observation.state[ranges.position.start + 2] = 0.3;
    observation.state[ranges.quaternion.start] = 1.0;
    observation
}

fn meta(step: u64) -> StateMeta {
    StateMeta {
        sim_time_s: step as f64 * 0.04,
        episode: 7,
        episode_step: step,
        fallen: false,
    }
}

fn valid_state(stamper: &mut Stamper, robot: &BenchRobot) -> proto::State {
    state_message(stamper.header(), "r0", &observation(robot), meta(3))
}

fn hostile_state(rng: &mut ChaCha8Rng, robot: &BenchRobot) -> proto::State {
    let mut stamper = Stamper::new("fuzz");
    let mut state = valid_state(&mut stamper, robot);
    state.header = header(&mut stamper, rng);
    match rng.gen_range(0..8) {
        0 => hostile_len(rng, &mut state.position),
        1 => hostile_len(rng, &mut state.orientation_wxyz),
        2 => state.orientation_wxyz = vec![0.0; 4],
        3 => hostile_len(rng, &mut state.joint_positions),
        4 => hostile_len(rng, &mut state.joint_velocities),
        5 => hostile_len(rng, &mut state.damage),
        6 => hostile_len(rng, &mut state.angular_velocity),
        _ => hostile_len(rng, &mut state.linear_velocity),
    }
    if rng.gen_bool(0.2) {
        state.robot_id = "r1".into();
    }
    state
}

fn hostile_state_bytes(rng: &mut ChaCha8Rng, robot: &BenchRobot) -> Vec<u8> {
    hostile_state(rng, robot).encode_to_vec()
}

fn hostile_action(rng: &mut ChaCha8Rng, robot: &BenchRobot) -> Vec<u8> {
    let mut stamper = Stamper::new("fuzz");
    let mut commands = vec![0.1; robot.motors()];
    hostile_len(rng, &mut commands);
    proto::Action {
        header: header(&mut stamper, rng),
        robot_id: if rng.gen_bool(0.2) { "r1" } else { "r0" }.into(),
        state_sequence: if rng.gen_bool(0.5) { u64::MAX } else { 3 },
        commands,
        model_version: rng.gen(),
        plan_state_sequence: rng.gen(),
    }
    .encode_to_vec()
}

fn hostile_transition(rng: &mut ChaCha8Rng, robot: &BenchRobot) -> Vec<u8> {
    let mut stamper = Stamper::new("fuzz");
    let mut action = vec![0.1; robot.motors()];
    let (mut state, mut next) = (
        valid_state(&mut stamper, robot),
        valid_state(&mut stamper, robot),
    );
    match rng.gen_range(0..4) {
        0 => state = hostile_state(rng, robot),
        1 => next = hostile_state(rng, robot),
        2 => next.episode = 8,
        _ => hostile_len(rng, &mut action),
    }
    proto::Transition {
        header: header(&mut stamper, rng),
        robot_id: "r0".into(),
        state: (!rng.gen_bool(0.1)).then_some(state),
        action,
        next_state: (!rng.gen_bool(0.1)).then_some(next),
        safe_action: rng.gen(),
    }
    .encode_to_vec()
}

/// A motor index: mostly the robot's own, sometimes past its last motor.
fn some_motor(rng: &mut ChaCha8Rng, robot: &BenchRobot) -> u32 {
    rng.gen_range(0..robot.motors() as u32 + 4)
}

fn hostile_fault(rng: &mut ChaCha8Rng, robot: &BenchRobot) -> Vec<u8> {
    let mut stamper = Stamper::new("fuzz");
    proto::FaultCommand {
        header: header(&mut stamper, rng),
        robot_id: "r0".into(),
        motor: rng.gen_bool(0.8).then(|| some_motor(rng, robot)),
        mode: rng.gen_range(-1..7),
        weak_factor: if rng.gen_bool(0.5) {
            hostile_f64(rng)
        } else {
            rng.gen()
        },
    }
    .encode_to_vec()
}

fn hostile_damage_event(rng: &mut ChaCha8Rng, robot: &BenchRobot) -> Vec<u8> {
    let mut stamper = Stamper::new("fuzz");
    let mut damage = vec![1.0; robot.motors()];
    hostile_len(rng, &mut damage);
    let faults = (0..rng.gen_range(0..4))
        .map(|_| proto::MotorStatus {
            motor: some_motor(rng, robot),
            name: "x".into(),
            mode: rng.gen_range(-1..7),
            weak_factor: hostile_f64(rng),
        })
        .collect();
    proto::DamageEvent {
        header: header(&mut stamper, rng),
        robot_id: "r0".into(),
        damage,
        faults,
        cause: "fuzz".into(),
        state_sequence: rng.gen(),
    }
    .encode_to_vec()
}

fn hostile_reward(rng: &mut ChaCha8Rng) -> Vec<u8> {
    let mut stamper = Stamper::new("fuzz");
    let mut pick = || {
        if rng.gen_bool(0.3) {
            hostile_f64(rng)
        } else {
            rng.gen_range(-2.0..30.0)
        }
    };
    let mut spec = proto::RewardSpec {
        header: None,
        robot_id: "r0".into(),
        objective: 0,
        heading_deg: pick(),
        speed: pick(),
        control_cost: pick(),
        tilt_cost: pick(),
        height_target: Some(pick()),
        height_cost: pick(),
        heading_cost: pick(),
        fall_penalty: pick(),
        fall_height: Some(pick()),
        fall_tilt_deg: Some(pick()),
        dead_knee_height_target: Some(pick()),
        dead_knee_heading_cost: Some(pick()),
        dead_knee_fall_tilt_deg: Some(pick()),
        dead_hip_height_target: Some(pick()),
        dead_hip_heading_cost: Some(pick()),
        dead_hip_fall_tilt_deg: Some(pick()),
    };
    spec.header = header(&mut stamper, rng);
    spec.objective = rng.gen_range(-1..6);
    spec.encode_to_vec()
}

fn hostile_estimate(rng: &mut ChaCha8Rng, robot: &BenchRobot) -> Vec<u8> {
    let mut stamper = Stamper::new("fuzz");
    let mut message = valid_estimate(&mut stamper, robot);
    message.header = header(&mut stamper, rng);
    hostile_len(rng, &mut message.damage);
    if rng.gen_bool(0.5) {
        hostile_len(rng, &mut message.motor_damage);
    }
    message.margin_nats = hostile_f64(rng);
    message.encode_to_vec()
}

fn valid_estimate(stamper: &mut Stamper, robot: &BenchRobot) -> proto::DamageEstimate {
    let estimate = DamageEstimate {
        vector: vec![1.0; robot.motors()],
        candidate: 0,
        probabilities: vec![1.0],
        motor_damage: vec![0.0; robot.motors()],
        margin: 3.0,
        steps_since_change: 10,
        changed: false,
        window_fill: 10,
    };
    let meta = EstimateMeta {
        state_sequence: 4,
        since_change_s: 0.4,
        model_version: 1,
    };
    damage_estimate_message(stamper.header(), "r0", &estimate, meta)
}

fn valid_robot_spec(stamper: &mut Stamper, robot: &BenchRobot) -> proto::RobotSpec {
    robot_spec_message(stamper.header(), "r0", &robot.description)
}

/// The robot's spec with its lists cut, grown or poisoned and its numbers changed.
fn hostile_robot_spec(rng: &mut ChaCha8Rng, robot: &BenchRobot) -> Vec<u8> {
    let mut stamper = Stamper::new("fuzz");
    let mut spec = valid_robot_spec(&mut stamper, robot);
    spec.header = header(&mut stamper, rng);
    match rng.gen_range(0..5) {
        0 => spec
            .motor_names
            .truncate(rng.gen_range(0..spec.motor_names.len())),
        1 => {
            let i = rng.gen_range(0..spec.motor_names.len());
            spec.motor_names[i] = match rng.gen_range(0..3) {
                0 => String::new(),
                1 => spec.motor_names[0].clone(),
                _ => "x".repeat(rng.gen_range(60..100)),
            };
        }
        2 => spec.state_dim = rng.gen(),
        3 => {
            let i = rng.gen_range(0..spec.stand_pose.len());
            spec.stand_pose[i] = [f64::NAN, f64::INFINITY, 1e300][rng.gen_range(0..3)];
        }
        _ => {
            let i = rng.gen_range(0..spec.action_scale.len());
            spec.action_scale[i] = [0.0, -1.0, f64::NAN][rng.gen_range(0..3)];
            spec.stand_pose
                .truncate(rng.gen_range(0..=spec.stand_pose.len()));
        }
    }
    spec.encode_to_vec()
}

/// A small real checkpoint (a 5-member ensemble of 8-unit layers), for model updates.
fn small_checkpoint(layout: &StateLayout) -> Vec<u8> {
    let config = ModelConfig {
        ensemble_size: 5,
        hidden: vec![8, 8],
        weight_decay: vec![0.0; 3],
        ..ModelConfig::default()
    };
    let model = DynamicsModel::new(config, layout.clone()).expect("a valid model config");
    checkpoint::to_bytes(&model).expect("an in-memory checkpoint")
}

fn hostile_model_update(rng: &mut ChaCha8Rng, checkpoint: &[u8]) -> Vec<u8> {
    let mut bytes = checkpoint.to_vec();
    match rng.gen_range(0..3) {
        0 => bytes = (0..rng.gen_range(0..200)).map(|_| rng.gen()).collect(),
        1 => mutate(rng, &mut bytes),
        // The safetensors header: lengths, dtypes, shapes, offsets.
        _ => {
            let end = bytes.len().min(400);
            for _ in 0..rng.gen_range(1..4) {
                let i = rng.gen_range(0..end);
                bytes[i] = rng.gen();
            }
        }
    }
    let mut stamper = Stamper::new("fuzz");
    proto::ModelUpdate {
        header: header(&mut stamper, rng),
        // Mostly honest order fields, so that most inputs reach the checkpoint's checks.
        version: if rng.gen_bool(0.9) {
            rng.gen_range(0..1000)
        } else {
            rng.gen()
        },
        epoch: if rng.gen_bool(0.9) {
            FUZZ_NOW_MS - rng.gen_range(0..1_000_000_000)
        } else {
            rng.gen()
        },
        checkpoint: bytes,
        validation: None,
        transitions: rng.gen(),
        train_seconds: hostile_f64(rng),
    }
    .encode_to_vec()
}

/// The planner's clock in the ModelUpdate handler: fixed, so that a run is reproducible.
const FUZZ_NOW_MS: u64 = 1_765_000_000_000;

/// Byte-level mutation of an encoding: flips, inserts, deletes, truncation, self-splices.
fn mutate(rng: &mut ChaCha8Rng, bytes: &mut Vec<u8>) {
    for _ in 0..rng.gen_range(1..5) {
        let len = bytes.len();
        match rng.gen_range(0..5) {
            0 if len > 0 => {
                let i = rng.gen_range(0..len);
                bytes[i] ^= 1 << rng.gen_range(0..8);
            }
            1 => {
                let i = rng.gen_range(0..=len);
                bytes.insert(i, rng.gen());
            }
            2 if len > 0 => {
                bytes.remove(rng.gen_range(0..len));
            }
            3 => bytes.truncate(rng.gen_range(0..=len)),
            _ if len > 1 => {
                let (a, b) = (rng.gen_range(0..len), rng.gen_range(0..len));
                let (from, to) = (a.min(b), a.max(b));
                let chunk = bytes[from..to].to_vec();
                let at = rng.gen_range(0..=bytes.len());
                bytes.splice(at..at, chunk);
            }
            _ => {}
        }
    }
}

/// `generate(rng, robot)` as a [`Generator`] for `robot`.
fn for_robot(
    robot: &Rc<BenchRobot>,
    generate: fn(&mut ChaCha8Rng, &BenchRobot) -> Vec<u8>,
) -> Generator {
    let robot = Rc::clone(robot);
    Box::new(move |rng| generate(rng, &robot))
}

fn targets(robot: &Rc<BenchRobot>) -> Vec<Target> {
    let mut stamper = Stamper::new("fuzz");
    let state = valid_state(&mut stamper, robot);
    let next = valid_state(&mut stamper, robot);
    let motors = robot.motors();
    let transition = proto::Transition {
        header: Some(stamper.header()),
        robot_id: "r0".into(),
        state: Some(state.clone()),
        action: vec![0.1; motors],
        next_state: Some(next),
        safe_action: false,
    };
    let planner = PlannerConfig::walking();
    let layout = robot.layout();
    let checkpoint = small_checkpoint(&layout);
    vec![
        Target {
            name: "State",
            examples: vec![state.encode_to_vec()],
            hostile: for_robot(robot, hostile_state_bytes),
            handle: Box::new(|b| {
                let m: proto::State = decode(b)?;
                crate::bus::codec::check_robot(&m.robot_id, "r0")?;
                observation_of(&m).map(drop)
            }),
        },
        Target {
            name: "Action",
            examples: vec![hostile_action(&mut ChaCha8Rng::seed_from_u64(1), robot)],
            hostile: for_robot(robot, hostile_action),
            handle: Box::new(move |b| {
                let m: proto::Action = decode(b)?;
                crate::bus::codec::check_robot(&m.robot_id, "r0")?;
                commands_of(&m, motors).map(drop)
            }),
        },
        Target {
            name: "Transition",
            examples: vec![transition.encode_to_vec()],
            hostile: for_robot(robot, hostile_transition),
            handle: Box::new(|b| transition_of(&decode(b)?).map(drop)),
        },
        Target {
            name: "FaultCommand",
            examples: vec![hostile_fault(&mut ChaCha8Rng::seed_from_u64(2), robot)],
            hostile: for_robot(robot, hostile_fault),
            handle: Box::new(move |b| fault_of(&decode(b)?, motors).map(drop)),
        },
        Target {
            name: "DamageEvent",
            examples: vec![hostile_damage_event(
                &mut ChaCha8Rng::seed_from_u64(3),
                robot,
            )],
            hostile: for_robot(robot, hostile_damage_event),
            handle: Box::new(|b| damage_of(&decode(b)?).map(drop)),
        },
        Target {
            name: "RewardSpec",
            examples: vec![hostile_reward(&mut ChaCha8Rng::seed_from_u64(4))],
            hostile: Box::new(hostile_reward),
            handle: Box::new(|b| {
                let spec = reward_spec_of(&decode(b)?)?;
                // The planner compiles what it accepts: that must not panic either.
                spec.compile(0.04).map(drop).map_err(BusError::Invalid)
            }),
        },
        Target {
            name: "DamageEstimate",
            examples: vec![valid_estimate(&mut stamper, robot).encode_to_vec()],
            hostile: for_robot(robot, hostile_estimate),
            handle: Box::new(|b| estimated_damage_of(&decode(b)?).map(drop)),
        },
        Target {
            name: "ModelUpdate",
            examples: vec![proto::ModelUpdate {
                header: Some(stamper.header()),
                version: 2,
                checkpoint: checkpoint.clone(),
                ..Default::default()
            }
            .encode_to_vec()],
            hostile: Box::new(move |rng| hostile_model_update(rng, &checkpoint)),
            // The planner's two checks: the order against a held model, then the checkpoint.
            handle: Box::new(move |b| {
                let update: proto::ModelUpdate = decode(b)?;
                update_is_newer(Some((0, 0)), &update, FUZZ_NOW_MS)?;
                model_of_update(&update, &planner).map(drop)
            }),
        },
        Target {
            name: "RobotSpec",
            examples: vec![valid_robot_spec(&mut stamper, robot).encode_to_vec()],
            hostile: for_robot(robot, hostile_robot_spec),
            // The planner's checks: the spec, then a model against it.
            handle: Box::new(move |b| {
                let shape = robot_spec_of(&decode(b)?)?;
                shape.check_model(&layout).map_err(BusError::Invalid)
            }),
        },
        Target {
            name: "ServiceStats",
            examples: vec![proto::ServiceStats {
                header: Some(stamper.header()),
                ..Default::default()
            }
            .encode_to_vec()],
            hostile: Box::new(|rng| {
                let mut bytes: Vec<u8> = (0..rng.gen_range(0..64)).map(|_| rng.gen()).collect();
                mutate(rng, &mut bytes);
                bytes
            }),
            handle: Box::new(|b| decode::<proto::ServiceStats>(b).map(drop)),
        },
    ]
}

/// Runs `inputs_per_type` inputs through every handler, the messages sized for `robot`.
pub fn run(robot: &BenchRobot, inputs_per_type: u64, seed: u64) -> FuzzReport {
    let began = std::time::Instant::now();
    let fuzzed = Rc::new(robot.clone());
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut types = BTreeMap::new();
    // Panics are caught and counted; the default hook would print each one.
    let hook = std::panic::take_hook();
    std::panic::set_hook(Box::new(|_| {}));
    for target in targets(&fuzzed) {
        let mut report = TypeReport::default();
        for i in 0..inputs_per_type {
            let input = match i % 4 {
                0 => (0..rng.gen_range(0..300)).map(|_| rng.gen()).collect(),
                1 => {
                    let mut bytes =
                        target.examples[rng.gen_range(0..target.examples.len())].clone();
                    mutate(&mut rng, &mut bytes);
                    bytes
                }
                _ => (target.hostile)(&mut rng),
            };
            report.inputs += 1;
            match std::panic::catch_unwind(AssertUnwindSafe(|| (target.handle)(&input))) {
                Ok(Ok(())) => report.accepted += 1,
                Ok(Err(e)) => *report.refused.entry(e.reason().to_string()).or_default() += 1,
                Err(_) => report.panics += 1,
            }
        }
        types.insert(target.name.to_string(), report);
    }
    std::panic::set_hook(hook);
    FuzzReport {
        robot: robot.description.source_name.clone(),
        motors: robot.motors(),
        seed,
        inputs_per_type,
        types,
        seconds: began.elapsed().as_secs_f64(),
    }
}

#[cfg(test)]
mod tests {
    use super::BenchRobot;

    #[test]
    fn no_bus_input_panics_a_handler_and_the_checks_past_decoding_are_reached() {
        let hexapod = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/hexapod.xml");
        for asset in [None, Some(hexapod.as_path())] {
            let robot = BenchRobot::load(asset).unwrap();
            let report = super::run(&robot, 2000, 7);
            assert_eq!(report.motors, robot.description.motor_count());
            assert_eq!(report.panics(), 0, "{report:#?}");
            for (name, t) in &report.types {
                let past_decoding: u64 = t
                    .refused
                    .iter()
                    .filter(|(reason, _)| {
                        !matches!(
                            reason.as_str(),
                            "malformed" | "missing_header" | "schema_version"
                        )
                    })
                    .map(|(_, n)| n)
                    .sum();
                assert!(t.inputs > 0, "{name}");
                if name != "ServiceStats" {
                    assert!(
                        past_decoding + t.accepted > t.inputs / 10,
                        "{name}: too few inputs got past decoding: {t:?}"
                    );
                }
            }
            // The valid examples (and some mutations) still pass: the handlers are not refusing
            // everything, and a motor past the robot's last is refused as one.
            for accepting in ["State", "ModelUpdate", "FaultCommand", "RobotSpec"] {
                assert!(
                    report.types[accepting].accepted > 0,
                    "{accepting}: {report:#?}"
                );
            }
            assert!(
                report.types["FaultCommand"].refused.get("unknown_motor") > Some(&0),
                "{report:#?}"
            );
        }
    }
}
