//! What a run writes and reads back: the metrics table, the replay snapshot (for `--resume`) and
//! the run's progress marker. Every file is written atomically.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};

use super::config::ResolvedConfig;
use crate::atomic_file;
use crate::evaluate::WalkMetrics;
use crate::model::ReplayBuffer;
use crate::sim::{Damage, TrajectoryPoint};

/// One evaluation episode of one iteration: a row of `metrics.csv`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MetricRow {
    pub iteration: usize,
    /// `train`, `test_single` or `test_pair`.
    pub split: String,
    pub damage: String,
    pub seed: u64,
    /// The environment's reward (x velocity) summed until the first fall, where the paper's
    /// episodes end (its curves).
    pub episode_reward: f64,
    /// Progress along x before the first fall, m.
    pub distance_x: f64,
    /// The first segment's displacement across the heading, m.
    pub lateral_drift: f64,
    /// The robot fell at least once (the episode goes on after a reset, as `hobble evaluate`).
    pub fell: bool,
    pub model_validation_nll: Option<f64>,
    /// `hobble evaluate`'s per-episode walking metrics (absent in runs made before them).
    #[serde(default)]
    pub falls: Option<u32>,
    #[serde(default)]
    pub falls_per_minute: Option<f64>,
    #[serde(default)]
    pub time_to_first_fall_s: Option<f64>,
    #[serde(default)]
    pub distance_before_first_fall_m: Option<f64>,
    #[serde(default)]
    pub mean_speed_m_s: Option<f64>,
    #[serde(default)]
    pub heading_drift_deg: Option<f64>,
    /// Wall seconds of the whole iteration (collection + training + evaluation).
    pub wall_seconds: f64,
}

impl MetricRow {
    /// The row of one evaluation episode measured by `hobble evaluate`'s tracker (wall seconds are
    /// filled in when the iteration ends). The reward is the paper's: x velocity summed until the
    /// first fall.
    pub fn of_walk(
        iteration: usize,
        split: &str,
        damage: &Damage,
        seed: u64,
        walk: &WalkMetrics,
        dt: f64,
        model_validation_nll: Option<f64>,
    ) -> Self {
        Self {
            iteration,
            split: split.to_string(),
            damage: damage.to_string(),
            seed,
            episode_reward: walk.distance_before_first_fall_m / dt,
            distance_x: walk.distance_before_first_fall_m,
            lateral_drift: walk.lateral_drift_m,
            fell: walk.falls > 0,
            model_validation_nll,
            wall_seconds: 0.0,
            falls: Some(walk.falls),
            falls_per_minute: Some(walk.falls_per_minute),
            time_to_first_fall_s: walk.time_to_first_fall_s,
            distance_before_first_fall_m: Some(walk.distance_before_first_fall_m),
            mean_speed_m_s: Some(walk.mean_speed_m_s),
            heading_drift_deg: Some(walk.heading_drift_deg),
        }
    }
}

/// Where a run folder keeps an iteration's evaluation paths (also the trot reference's).
pub fn trajectories_dir(run_dir: &Path, iteration: usize) -> PathBuf {
    run_dir
        .join("trajectories")
        .join(format!("iter-{iteration:03}"))
}

/// Writes one evaluation path as `<dir>/<trajectory_file_name>` (CSV of `TrajectoryPoint`s) and
/// returns the file name.
pub fn write_trajectory(
    dir: &Path,
    split: &str,
    damage: &Damage,
    points: &[TrajectoryPoint],
) -> Result<String> {
    let mut csv = csv::Writer::from_writer(Vec::new());
    for point in points {
        csv.serialize(point)?;
    }
    let name = super::trainer::trajectory_file_name(split, damage);
    atomic_file::write(&dir.join(&name), &csv.into_inner()?)?;
    Ok(name)
}

/// Marks how far a run got; written last in each iteration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    pub completed_iterations: usize,
    pub iterations: usize,
    pub transitions: usize,
}

pub struct RunFiles {
    pub dir: PathBuf,
}

impl RunFiles {
    pub fn new(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir.join("checkpoints"))
            .with_context(|| format!("creating {}", dir.display()))?;
        Ok(Self {
            dir: dir.to_path_buf(),
        })
    }

    pub fn metrics(&self) -> PathBuf {
        self.dir.join("metrics.csv")
    }
    pub fn progress(&self) -> PathBuf {
        self.dir.join("progress.json")
    }
    pub fn replay(&self) -> PathBuf {
        self.dir.join("replay.safetensors")
    }
    pub fn model(&self) -> PathBuf {
        self.dir.join("model.safetensors")
    }
    pub fn config(&self) -> PathBuf {
        self.dir.join("config.resolved.toml")
    }
    pub fn checkpoint(&self, iteration: usize) -> PathBuf {
        self.dir
            .join("checkpoints")
            .join(format!("iter-{iteration:03}.safetensors"))
    }
    pub fn trajectories(&self, iteration: usize) -> PathBuf {
        trajectories_dir(&self.dir, iteration)
    }

    pub fn read_progress(&self) -> Result<Option<Progress>> {
        let path = self.progress();
        if !path.exists() {
            return Ok(None);
        }
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        Ok(Some(
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?,
        ))
    }

    pub fn write_progress(&self, progress: &Progress) -> Result<()> {
        atomic_file::write(
            &self.progress(),
            serde_json::to_string_pretty(progress)?.as_bytes(),
        )
    }
}

/// Whether the run in `files` is complete by its metrics alone: its resolved config is
/// `config`'s and metrics.csv holds the final iteration (written once per iteration, after its
/// evaluation). For runs whose progress marker is gone, as in committed results.
pub fn complete_by_metrics(files: &RunFiles, config: &ResolvedConfig) -> Result<bool> {
    if !files.metrics().is_file() || !files.config().is_file() {
        return Ok(false);
    }
    let previous = std::fs::read_to_string(files.config())
        .with_context(|| format!("reading {}", files.config().display()))?;
    if previous != toml::to_string(config).context("serialising the resolved config")? {
        return Ok(false);
    }
    let last = config.run.iterations.saturating_sub(1);
    Ok(read_metrics(&files.metrics())?
        .iter()
        .any(|row| row.iteration >= last))
}

pub fn write_metrics(path: &Path, rows: &[MetricRow]) -> Result<()> {
    let mut csv = csv::Writer::from_writer(Vec::new());
    for row in rows {
        csv.serialize(row)?;
    }
    atomic_file::write(path, &csv.into_inner()?)
}

pub fn read_metrics(path: &Path) -> Result<Vec<MetricRow>> {
    let mut reader =
        csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    reader
        .deserialize()
        .map(|row| row.with_context(|| format!("parsing {}", path.display())))
        .collect()
}

fn f32_bytes(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Saves the replay set as safetensors: per segment `{i}.states`, `{i}.actions`, `{i}.context`,
/// the episode ids and dimensions in the metadata.
pub fn save_replay(path: &Path, replay: &ReplayBuffer) -> Result<()> {
    let mut buffers: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    let mut episodes = Vec::new();
    for (i, segment) in replay.segments().iter().enumerate() {
        let n = segment.len(replay.action_dim);
        buffers.push((
            format!("{i}.states"),
            vec![n + 1, replay.state_dim],
            f32_bytes(&segment.states),
        ));
        buffers.push((
            format!("{i}.actions"),
            vec![n, replay.action_dim],
            f32_bytes(&segment.actions),
        ));
        buffers.push((
            format!("{i}.context"),
            vec![replay.context_dim],
            f32_bytes(&segment.context),
        ));
        episodes.push(segment.episode);
    }
    let views: Vec<(String, TensorView<'_>)> = buffers
        .iter()
        .map(|(name, shape, data)| {
            Ok((
                name.clone(),
                TensorView::new(Dtype::F32, shape.clone(), data)?,
            ))
        })
        .collect::<Result<_, safetensors::SafeTensorError>>()?;
    let mut metadata = HashMap::new();
    metadata.insert("format".into(), "hobble-replay".into());
    metadata.insert(
        "dims".into(),
        serde_json::to_string(&[replay.state_dim, replay.action_dim, replay.context_dim])?,
    );
    metadata.insert("episodes".into(), serde_json::to_string(&episodes)?);
    atomic_file::write(path, &safetensors::serialize(views, Some(metadata))?)
}

/// Loads the first `limit` transitions of a replay snapshot.
pub fn load_replay(path: &Path, limit: usize) -> Result<ReplayBuffer> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let (_, header) = SafeTensors::read_metadata(&bytes)
        .with_context(|| format!("{} is not a replay snapshot", path.display()))?;
    let meta = header.metadata().clone().unwrap_or_default();
    if meta.get("format").map(String::as_str) != Some("hobble-replay") {
        bail!("{} is not a hobble replay snapshot", path.display());
    }
    let dims: [usize; 3] =
        serde_json::from_str(meta.get("dims").map(String::as_str).unwrap_or("null"))?;
    let episodes: Vec<u64> =
        serde_json::from_str(meta.get("episodes").map(String::as_str).unwrap_or("null"))?;
    let tensors = SafeTensors::deserialize(&bytes)?;
    let read = |name: String| -> Result<Vec<f32>> {
        let view = tensors
            .tensor(&name)
            .with_context(|| format!("{}: tensor {name} missing", path.display()))?;
        Ok(view
            .data()
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect())
    };
    if dims[0] == 0 || dims[1] == 0 {
        bail!(
            "{}: dims {dims:?}: a state and an action need at least one value",
            path.display()
        );
    }
    let mut replay = ReplayBuffer::new(dims[0], dims[1], dims[2]);
    for (i, &episode) in episodes.iter().enumerate() {
        let states = read(format!("{i}.states"))?;
        let actions = read(format!("{i}.actions"))?;
        let context = read(format!("{i}.context"))?;
        let (s, a) = (dims[0], dims[1]);
        // A hostile or torn file: the sizes must agree with the dims, or indexing would panic.
        let steps = actions.len() / a;
        if actions.len() != steps * a || states.len() != (steps + 1) * s || context.len() != dims[2]
        {
            bail!(
                "{}: segment {i} holds {} state, {} action and {} damage values, which do not fit dims {dims:?}",
                path.display(),
                states.len(),
                actions.len(),
                context.len()
            );
        }
        for t in 0..steps {
            if replay.len() == limit {
                return Ok(replay);
            }
            // Re-pushing reproduces the segmentation: segments only ever split where `push` splits.
            replay.push(
                episode,
                &states[t * s..(t + 1) * s],
                &actions[t * a..(t + 1) * a],
                &states[(t + 1) * s..(t + 2) * s],
                &context,
            )?;
        }
    }
    Ok(replay)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn replay_with(steps: usize) -> ReplayBuffer {
        let mut replay = ReplayBuffer::new(3, 2, 1);
        for t in 0..steps {
            let x = t as f32;
            replay
                .push(
                    4,
                    &[x, x, x],
                    &[0.5, -0.5],
                    &[x + 1.0, x + 1.0, x + 1.0],
                    &[1.0],
                )
                .unwrap();
        }
        replay
    }

    #[test]
    fn a_replay_round_trips_and_a_hostile_file_is_an_error_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("replay.safetensors");
        save_replay(&path, &replay_with(5)).unwrap();
        let back = load_replay(&path, usize::MAX).unwrap();
        assert_eq!(
            (back.len(), back.segments().len(), back.state(0, 4)),
            (5, 1, &[4.0f32, 4.0, 4.0][..])
        );
        assert_eq!(load_replay(&path, 3).unwrap().len(), 3);

        // The same tensors under dims that do not fit them, or zero dims: errors naming the file.
        let bytes = std::fs::read(&path).unwrap();
        let (header_len, _) = SafeTensors::read_metadata(&bytes).unwrap();
        let header = String::from_utf8(bytes[8..8 + header_len].to_vec()).unwrap();
        for dims in ["[9,2,1]", "[0,2,1]", "[3,0,1]", "[3,2,4]"] {
            let forged = header.replace("[3,2,1]", dims);
            assert_eq!(
                forged.len(),
                header.len(),
                "the forged header keeps its length"
            );
            let mut hostile = bytes.clone();
            hostile[8..8 + header_len].copy_from_slice(forged.as_bytes());
            let file = dir.path().join("hostile.safetensors");
            std::fs::write(&file, &hostile).unwrap();
            let error = load_replay(&file, usize::MAX).expect_err(dims).to_string();
            assert!(error.contains("hostile.safetensors"), "{dims}: {error}");
        }
        std::fs::write(
            dir.path().join("torn.safetensors"),
            &bytes[..bytes.len() / 2],
        )
        .unwrap();
        assert!(load_replay(&dir.path().join("torn.safetensors"), usize::MAX).is_err());
    }
}
