//! The model-server's replay set on disk: append-only segment files of length-delimited
//! `Transition` messages (the wire format itself, so any protobuf reader can inspect them), and the
//! newest `capacity` transitions in memory. A restart reads every segment back; a record cut off by
//! a crash is cut from the file (and reported), everything before it is kept.

use std::collections::VecDeque;
use std::fs::{self, File, OpenOptions};
use std::hash::{Hash, Hasher};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context, Result};
use prost::Message;

use crate::bus::codec::{transition_of, CheckedTransition};
use crate::bus::proto;
use crate::model::ReplayBuffer;
use crate::sim::{NUM_MOTORS, STATE_DIM};

/// Transitions per held-out unit: whole runs of 50 steps are held out, so that a validation
/// sample's neighbours are not in the training data.
const HOLDOUT_CHUNK_STEPS: u64 = 50;

#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Recovery {
    pub segments: usize,
    pub records: usize,
    /// Bytes cut from the end of a segment whose last record was incomplete.
    pub truncated_bytes: u64,
    /// Records on disk that failed the checks (kept on disk, not loaded).
    pub invalid_records: usize,
}

struct SegmentFile {
    path: PathBuf,
    records: usize,
}

pub struct ReplayStore {
    dir: PathBuf,
    segment_records: usize,
    capacity: usize,
    segments: VecDeque<SegmentFile>,
    writer: Option<BufWriter<File>>,
    memory: VecDeque<CheckedTransition>,
    next_segment: u64,
}

fn segment_name(index: u64) -> String {
    format!("segment-{index:08}.pb")
}

impl ReplayStore {
    /// Opens (or creates) the store in `dir` and loads what is there.
    pub fn open(dir: &Path, segment_records: usize, capacity: usize) -> Result<(Self, Recovery)> {
        if segment_records == 0 || capacity == 0 {
            return Err(anyhow!(
                "replay segment_records and capacity must be positive"
            ));
        }
        fs::create_dir_all(dir)
            .with_context(|| format!("creating the replay folder {}", dir.display()))?;
        let mut indices: Vec<(u64, PathBuf)> = fs::read_dir(dir)
            .with_context(|| format!("listing {}", dir.display()))?
            .filter_map(|entry| entry.ok().map(|e| e.path()))
            .filter_map(|path| {
                let name = path.file_name()?.to_str()?;
                let index = name
                    .strip_prefix("segment-")?
                    .strip_suffix(".pb")?
                    .parse()
                    .ok()?;
                Some((index, path))
            })
            .collect();
        indices.sort();
        let mut store = Self {
            dir: dir.to_path_buf(),
            segment_records,
            capacity,
            segments: VecDeque::new(),
            writer: None,
            memory: VecDeque::new(),
            next_segment: indices.last().map_or(0, |(i, _)| i + 1),
        };
        let mut recovery = Recovery::default();
        for (_, path) in indices {
            let (records, cut, invalid) = store.load_segment(&path)?;
            recovery.segments += 1;
            recovery.records += records;
            recovery.truncated_bytes += cut;
            recovery.invalid_records += invalid;
            store.segments.push_back(SegmentFile { path, records });
        }
        store.enforce_capacity()?;
        Ok((store, recovery))
    }

    fn load_segment(&mut self, path: &Path) -> Result<(usize, u64, usize)> {
        let bytes =
            fs::read(path).with_context(|| format!("reading replay segment {}", path.display()))?;
        let mut rest: &[u8] = &bytes;
        let (mut records, mut invalid) = (0, 0);
        while !rest.is_empty() {
            let before = rest;
            match proto::Transition::decode_length_delimited(&mut rest) {
                Ok(message) => {
                    records += 1;
                    match transition_of(&message) {
                        Ok(t) => self.remember(t),
                        Err(_) => invalid += 1,
                    }
                }
                Err(_) => {
                    let good = (bytes.len() - before.len()) as u64;
                    let cut = bytes.len() as u64 - good;
                    tracing::warn!(segment = %path.display(), kept_bytes = good, cut_bytes = cut, "replay segment ends in an incomplete record: cutting it");
                    let file = OpenOptions::new()
                        .write(true)
                        .open(path)
                        .with_context(|| format!("opening {} to cut it", path.display()))?;
                    file.set_len(good)
                        .with_context(|| format!("cutting {}", path.display()))?;
                    return Ok((records, cut, invalid));
                }
            }
        }
        Ok((records, 0, invalid))
    }

    fn remember(&mut self, transition: CheckedTransition) {
        if self.memory.len() == self.capacity {
            self.memory.pop_front();
        }
        self.memory.push_back(transition);
    }

    /// Writes the message to the current segment (flushed to the OS before returning) and keeps
    /// the checked transition in memory.
    pub fn append(
        &mut self,
        message: &proto::Transition,
        checked: CheckedTransition,
    ) -> Result<()> {
        if self
            .segments
            .back()
            .is_none_or(|s| s.records >= self.segment_records)
            || self.writer.is_none()
        {
            self.start_segment()?;
        }
        let writer = self.writer.as_mut().expect("a segment was just started");
        let segment = self
            .segments
            .back_mut()
            .expect("a segment was just started");
        writer
            .write_all(&message.encode_length_delimited_to_vec())
            .and_then(|_| writer.flush())
            .with_context(|| format!("appending to {}", segment.path.display()))?;
        segment.records += 1;
        self.remember(checked);
        self.enforce_capacity()
    }

    fn start_segment(&mut self) -> Result<()> {
        if let Some(mut writer) = self.writer.take() {
            writer.flush()?;
            writer
                .get_ref()
                .sync_all()
                .context("syncing the finished replay segment")?;
        }
        let path = self.dir.join(segment_name(self.next_segment));
        self.next_segment += 1;
        let file = OpenOptions::new()
            .create_new(true)
            .append(true)
            .open(&path)
            .with_context(|| format!("creating replay segment {}", path.display()))?;
        // The new file's name must survive a crash too, not only its records.
        crate::atomic_file::sync_parent(&path)?;
        self.writer = Some(BufWriter::new(file));
        self.segments.push_back(SegmentFile { path, records: 0 });
        Ok(())
    }

    /// Deletes the oldest segments while the others still hold `capacity` transitions.
    fn enforce_capacity(&mut self) -> Result<()> {
        let mut total: usize = self.segments.iter().map(|s| s.records).sum();
        while self.segments.len() > 1 && total - self.segments[0].records >= self.capacity {
            let oldest = self.segments.pop_front().expect("checked non-empty");
            total -= oldest.records;
            fs::remove_file(&oldest.path).with_context(|| {
                format!("deleting old replay segment {}", oldest.path.display())
            })?;
            tracing::info!(segment = %oldest.path.display(), "replay capacity reached: deleted the oldest segment");
        }
        Ok(())
    }

    pub fn len(&self) -> usize {
        self.memory.len()
    }

    pub fn is_empty(&self) -> bool {
        self.memory.is_empty()
    }

    pub fn snapshot(&self) -> Vec<CheckedTransition> {
        self.memory.iter().cloned().collect()
    }
}

fn episode_key(robot: &str, episode: u64) -> u64 {
    let mut hasher = std::collections::hash_map::DefaultHasher::new();
    (robot, episode).hash(&mut hasher);
    hasher.finish()
}

fn as_f32(values: &[f64]) -> Vec<f32> {
    values.iter().map(|&v| v as f32).collect()
}

/// Splits transitions into training and held-out replay buffers (whole 50-step chunks of an
/// episode, one in `holdout_every`), each episode's steps in order so segments form correctly.
pub fn replay_buffers(
    transitions: &[CheckedTransition],
    holdout_every: u64,
) -> (ReplayBuffer, ReplayBuffer) {
    let mut order: Vec<&CheckedTransition> = transitions.iter().collect();
    order.sort_by(|a, b| (&a.robot, a.episode, a.step).cmp(&(&b.robot, b.episode, b.step)));
    let mut train = ReplayBuffer::new(STATE_DIM, NUM_MOTORS, NUM_MOTORS);
    let mut holdout = ReplayBuffer::new(STATE_DIM, NUM_MOTORS, NUM_MOTORS);
    for t in order {
        let episode_key = episode_key(&t.robot, t.episode);
        // Every holdout_every-th chunk, starting at an offset that differs between episodes.
        let held = holdout_every > 0
            && (t.step / HOLDOUT_CHUNK_STEPS)
                .wrapping_add(episode_key)
                .is_multiple_of(holdout_every);
        let target = if held { &mut holdout } else { &mut train };
        // Checked finite and sized on the way in.
        let _ = target.push(
            episode_key,
            &as_f32(&t.state.state),
            &as_f32(&t.action),
            &as_f32(&t.next.state),
            &as_f32(&t.state.damage),
        );
    }
    (train, holdout)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::codec::{state_message, StateMeta};
    use crate::bus::Stamper;
    use crate::sim::{EnvConfig, QuadrupedEnv};

    fn transitions(n: usize) -> Vec<proto::Transition> {
        let mut env = QuadrupedEnv::new(EnvConfig::default()).unwrap();
        let mut obs = env.reset(3);
        let mut stamper = Stamper::new("test");
        (0..n as u64)
            .map(|step| {
                let action = [0.3 * ((step as f64) * 0.7).sin(); NUM_MOTORS];
                let next = env.step(&action).unwrap().observation;
                let meta = |s| StateMeta {
                    sim_time_s: 0.0,
                    episode: 0,
                    episode_step: s,
                    fallen: false,
                };
                let message = proto::Transition {
                    header: Some(stamper.header()),
                    robot_id: "r0".into(),
                    state: Some(state_message(stamper.header(), "r0", &obs, meta(step))),
                    action: action.to_vec(),
                    next_state: Some(state_message(stamper.header(), "r0", &next, meta(step + 1))),
                    safe_action: false,
                };
                obs = next;
                message
            })
            .collect()
    }

    #[test]
    fn a_restart_loses_nothing_and_a_torn_record_is_cut() {
        let dir = tempfile::tempdir().unwrap();
        let messages = transitions(25);
        {
            let (mut store, recovery) = ReplayStore::open(dir.path(), 10, 1000).unwrap();
            assert_eq!(recovery, Recovery::default());
            for m in &messages {
                store.append(m, transition_of(m).unwrap()).unwrap();
            }
            assert_eq!(store.len(), 25);
        }
        let (store, recovery) = ReplayStore::open(dir.path(), 10, 1000).unwrap();
        assert_eq!(
            (
                recovery.segments,
                recovery.records,
                recovery.truncated_bytes
            ),
            (3, 25, 0)
        );
        assert_eq!(
            store.snapshot(),
            messages
                .iter()
                .map(|m| transition_of(m).unwrap())
                .collect::<Vec<_>>()
        );
        drop(store);

        // A crash mid-write leaves half a record at the end of the newest segment.
        let last = dir.path().join(segment_name(2));
        let mut bytes = fs::read(&last).unwrap();
        let whole = bytes.len();
        bytes.extend_from_slice(&messages[0].encode_length_delimited_to_vec()[..40]);
        fs::write(&last, &bytes).unwrap();
        let (store, recovery) = ReplayStore::open(dir.path(), 10, 1000).unwrap();
        assert_eq!((recovery.records, recovery.truncated_bytes), (25, 40));
        assert_eq!(fs::metadata(&last).unwrap().len() as usize, whole);
        assert_eq!(store.len(), 25);
    }

    #[test]
    fn capacity_drops_the_oldest_segments() {
        let dir = tempfile::tempdir().unwrap();
        let messages = transitions(35);
        let (mut store, _) = ReplayStore::open(dir.path(), 10, 15).unwrap();
        for m in &messages {
            store.append(m, transition_of(m).unwrap()).unwrap();
        }
        assert_eq!(store.len(), 15);
        let files = fs::read_dir(dir.path()).unwrap().count();
        assert_eq!(files, 2, "segments 2 and 3 hold the newest 15");
    }

    #[test]
    fn held_out_chunks_are_disjoint_from_training() {
        let messages = transitions(200);
        let checked: Vec<_> = messages.iter().map(|m| transition_of(m).unwrap()).collect();
        let (train, holdout) = replay_buffers(&checked, 2);
        assert_eq!(train.len() + holdout.len(), 200);
        assert_eq!((train.len(), holdout.len()), (100, 100));
    }
}
