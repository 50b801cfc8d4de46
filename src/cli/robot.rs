//! `hobble robot`: what hobble reads from a robot's MJCF and sidecar, or the element at fault.

use std::path::PathBuf;

use anyhow::{Context, Result};

use crate::robot::{RobotDescription, RobotSidecar};
use crate::sim::env::load_model;
use crate::sim::StateSet;

#[derive(Debug, clap::Args)]
pub struct RobotArgs {
    /// The robot's MJCF; without it, the quadruped compiled into hobble
    /// (assets/quadruped.xml with assets/quadruped.toml).
    pub mjcf: Option<PathBuf>,
    /// The sidecar TOML (stand keyframe, action scale; assets/quadruped.toml documents the keys).
    /// Default: the MJCF's path with the extension `.toml`.
    #[arg(long)]
    pub sidecar: Option<PathBuf>,
}

pub fn run(args: RobotArgs) -> Result<()> {
    let robot = match &args.mjcf {
        None => RobotDescription::quadruped()?,
        Some(mjcf) => {
            let (model, source_name) = load_model(Some(mjcf))?;
            let sidecar_path = args
                .sidecar
                .clone()
                .unwrap_or_else(|| mjcf.with_extension("toml"));
            let sidecar = RobotSidecar::read(&sidecar_path)?;
            RobotDescription::from_model(&model, &source_name, &sidecar)
                .with_context(|| format!("reading {source_name} as a robot"))?
        }
    };
    print!("{}", summary(&robot));
    Ok(())
}

fn summary(robot: &RobotDescription) -> String {
    use std::fmt::Write;
    let mut out = String::new();
    let _ = writeln!(out, "robot {}", robot.source_name);
    let _ = writeln!(out, "torso: body `{}` (free joint)", robot.torso);
    let _ = writeln!(
        out,
        "motors: {} (the order of actions, damage vectors and joints in the state)",
        robot.motor_count()
    );
    let _ = writeln!(
        out,
        "  {:>2}  {:<12} {:<12} {:>6} {:>16} {:>7} {:>6}  lockable",
        "#", "name", "joint", "gear", "range rad", "stand", "scale"
    );
    for (i, motor) in robot.motors.iter().enumerate() {
        let range = motor
            .range
            .map(|(low, high)| format!("[{low:.2}, {high:.2}]"))
            .unwrap_or_else(|| "none".into());
        let _ = writeln!(
            out,
            "  {i:>2}  {:<12} {:<12} {:>6.2} {range:>16} {:>7.3} {:>6.3}  {}",
            motor.name,
            motor.joint,
            motor.gear,
            motor.stand,
            motor.action_scale,
            if motor.lock_constraint.is_some() {
                "yes"
            } else {
                "no"
            }
        );
    }
    let r = robot.state_ranges();
    let _ = writeln!(
        out,
        "state: {} numbers (paper): position {:?}, quaternion {:?}, linear velocity {:?}, \
         joint angles {:?}, joint velocities {:?}; with the angular velocity {:?}: {}",
        robot.state_dim(StateSet::Paper),
        r.position,
        r.quaternion,
        r.linear_velocity,
        r.joint_angles,
        r.joint_velocities,
        r.angular_velocity,
        robot.state_dim(StateSet::AngularVelocity)
    );
    let layout = robot.state_layout(StateSet::Paper);
    let _ = writeln!(
        out,
        "damage vector: {} numbers; model input {} (state without x, y: {}; damage {}; action {})",
        layout.context_dim,
        layout.input_dim(true),
        layout.kept_inputs().len(),
        layout.context_dim,
        layout.action_dim
    );
    let name = |motor: usize| robot.motors[motor].name.as_str();
    if robot.gait.is_empty() {
        let _ = writeln!(out, "gait: none (no `gait` in the sidecar)");
    } else {
        let legs: Vec<String> = robot
            .gait
            .iter()
            .map(|leg| format!("{} + {} at {}", name(leg.hip), name(leg.knee), leg.phase))
            .collect();
        let _ = writeln!(
            out,
            "gait (hip + knee at phase, cycles): {}",
            legs.join("; ")
        );
    }
    match &robot.mirror {
        None => {
            let _ = writeln!(out, "mirror: none (no `mirror` in the sidecar)");
        }
        Some(map) => {
            let pairs: Vec<String> = map
                .iter()
                .enumerate()
                .filter(|&(motor, &image)| motor < image)
                .map(|(motor, &image)| format!("{} <-> {}", name(motor), name(image)))
                .collect();
            let _ = writeln!(out, "mirror: {}", pairs.join(", "));
        }
    }
    out
}
