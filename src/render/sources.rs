//! The poses of a run, from the files hobble writes: physics.csv (`hobble evaluate
//! --full-state`: MuJoCo's qpos, qvel and the damage at every control step) and MCAP recordings
//! of the bus (`hobble record`: every robot's states, each with its damage vector).

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};

use super::{Clip, RobotPose};
use crate::bus::codec::{decode, observation_of};
use crate::bus::{keys, proto};
use crate::sim::Damage;

/// Which episodes of a physics.csv to take; `None` fields match every episode.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EpisodeFilter {
    pub controller: Option<String>,
    /// A damage case in the spec syntax (`1:dead`, `0,5`), compared as parsed damage.
    pub damage: Option<Damage>,
    pub seed: Option<u64>,
}

/// Every episode of a physics.csv that `filter` matches, one clip each, in file order, for a robot
/// with `motors` motors (the one the file was written for: a damage case naming a motor it lacks
/// is refused). Files older than the `health` columns take the case's damage for the whole
/// episode.
pub fn physics_clips(path: &Path, filter: &EpisodeFilter, motors: usize) -> Result<Vec<Clip>> {
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("opening {}", path.display()))?;
    let headers = reader.headers()?.clone();
    let column = |name: &str| headers.iter().position(|h| h == name);
    let [controller_at, damage_at, seed_at, t_at] =
        ["controller", "damage", "seed", "t"].map(|name| {
            column(name).with_context(|| format!("{}: no `{name}` column", path.display()))
        });
    let (controller_at, damage_at, seed_at, t_at) = (controller_at?, damage_at?, seed_at?, t_at?);
    let qpos_at: Vec<usize> = (0..).map_while(|i| column(&format!("qpos{i}"))).collect();
    let velocity_at: Vec<usize> = (0..3).filter_map(|i| column(&format!("qvel{i}"))).collect();
    let health_at: Vec<usize> = (0..).map_while(|i| column(&format!("health{i}"))).collect();
    if !health_at.is_empty() && health_at.len() != motors {
        bail!(
            "{}: {} health columns, but the robot drawn has {motors} motors (render it with the \
             --asset the run simulated)",
            path.display(),
            health_at.len()
        );
    }
    if qpos_at.len() < 7 {
        bail!(
            "{}: no qpos0.. columns (write it with `hobble evaluate --full-state`)",
            path.display()
        );
    }
    let mut clips: Vec<Clip> = Vec::new();
    let mut keys: Vec<(String, String, u64)> = Vec::new();
    for (line, row) in reader.records().enumerate() {
        let row = row.with_context(|| format!("{} row {}", path.display(), line + 2))?;
        let at = |i: usize| row.get(i).unwrap_or("");
        let number = |i: usize| -> Result<f64> {
            let text = at(i);
            text.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .with_context(|| {
                    format!(
                        "{} row {}, column {}: `{text}` is not a finite number",
                        path.display(),
                        line + 2,
                        headers.get(i).unwrap_or("?")
                    )
                })
        };
        let key = (
            at(controller_at).to_string(),
            at(damage_at).to_string(),
            at(seed_at)
                .parse::<u64>()
                .with_context(|| format!("{} row {}: bad seed", path.display(), line + 2))?,
        );
        let damage: Damage = key
            .1
            .parse()
            .map_err(anyhow::Error::from)
            .and_then(|d: Damage| d.check_motors(motors).map(|()| d).map_err(Into::into))
            .with_context(|| format!("{} row {}: damage `{}`", path.display(), line + 2, key.1))?;
        let wanted = filter.controller.as_ref().is_none_or(|c| *c == key.0)
            && filter.damage.as_ref().is_none_or(|d| *d == damage)
            && filter.seed.is_none_or(|s| s == key.2);
        if !wanted {
            continue;
        }
        let health = if health_at.is_empty() {
            damage.health_vector(motors)
        } else {
            health_at
                .iter()
                .map(|&i| number(i))
                .collect::<Result<_>>()?
        };
        let mut velocity = [0.0; 3];
        for (k, &i) in velocity_at.iter().enumerate() {
            velocity[k] = number(i)?;
        }
        let pose = RobotPose {
            t: number(t_at)?,
            qpos: qpos_at.iter().map(|&i| number(i)).collect::<Result<_>>()?,
            health,
            velocity,
        };
        match keys.iter().position(|k| *k == key) {
            Some(i) => clips[i].poses.push(pose),
            None => {
                clips.push(Clip {
                    title: format!("{} {} seed {}", key.0, key.1, key.2),
                    poses: vec![pose],
                });
                keys.push(key);
            }
        }
    }
    if clips.is_empty() {
        bail!("{}: no episode matches the choice", path.display());
    }
    Ok(clips)
}

/// Every robot's states in an MCAP recording (or `robot`'s alone), one clip per robot, times
/// from the sim's clock. `qpos_of` turns a state into MuJoCo's qpos
/// ([`super::SceneRenderer::qpos_of_observation`]). A state that does not decode is counted and
/// skipped; the count is returned beside the clips.
pub fn mcap_clips(
    path: &Path,
    robot: Option<&str>,
    qpos_of: &dyn Fn(&[f64]) -> Vec<f64>,
) -> Result<(Vec<Clip>, u64)> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let recording = crate::record::read_recording(&bytes)
        .with_context(|| format!("reading the MCAP file {}", path.display()))?;
    if let Some(reason) = &recording.truncated {
        tracing::warn!(
            "{} ends early ({reason}); rendering what it holds",
            path.display()
        );
    }
    let mut by_robot: BTreeMap<String, Vec<RobotPose>> = BTreeMap::new();
    let mut refused = 0u64;
    for message in &recording.messages {
        let Some(id) = keys::robot_of(&message.key) else {
            continue;
        };
        if message.key != keys::state(id) || robot.is_some_and(|r| r != id) {
            continue;
        }
        let Ok(state) = decode::<proto::State>(&message.payload) else {
            refused += 1;
            continue;
        };
        let Ok(observation) = observation_of(&state) else {
            refused += 1;
            continue;
        };
        let velocity = [
            observation.state[7],
            observation.state[8],
            observation.state[9],
        ];
        by_robot.entry(id.to_string()).or_default().push(RobotPose {
            t: state.sim_time_s,
            qpos: qpos_of(&observation.state),
            health: observation.damage,
            velocity,
        });
    }
    let clips: Vec<Clip> = by_robot
        .into_iter()
        .map(|(id, mut poses)| {
            poses.sort_by(|a, b| a.t.total_cmp(&b.t));
            let start = poses.first().map_or(0.0, |p| p.t);
            for pose in &mut poses {
                pose.t -= start;
            }
            Clip { title: id, poses }
        })
        .collect();
    if clips.is_empty() {
        bail!(
            "{}: no {}states in the recording",
            path.display(),
            robot.map_or(String::new(), |r| format!("`{r}` "))
        );
    }
    Ok((clips, refused))
}
