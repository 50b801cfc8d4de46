//! The model-server's replay set on disk: append-only segment files of framed `Transition`
//! messages, and the newest `capacity` transitions in memory. A record is
//! `"HBR1" | payload length (u32 LE) | CRC-32 of the payload (u32 LE) | payload` (the payload is
//! the protobuf wire format itself, so any protobuf reader can inspect it). A restart reads every
//! segment back: a damaged record is skipped and the reader finds the next whole one (a frame
//! whose CRC checks), a record cut off by a crash at the end is cut from the file; both are
//! reported. Segments written before framing (`.pb`, length-delimited messages) are still read.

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
use crate::sim::StateSet;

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
    /// Damaged stretches skipped inside segments (a bad CRC, a broken frame), and their bytes:
    /// the whole records after each were still loaded.
    pub skipped_spans: usize,
    pub skipped_bytes: u64,
}

/// Starts every framed record: a reader that lost its place finds the next record by it.
const RECORD_MAGIC: &[u8; 4] = b"HBR1";
const RECORD_HEADER: usize = 12;
/// Larger than any Transition (~1 kB): a longer length field is damage, not a record.
const MAX_RECORD_BYTES: usize = 1 << 20;

/// `record` framed for a segment file.
fn frame(payload: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(RECORD_HEADER + payload.len());
    out.extend_from_slice(RECORD_MAGIC);
    out.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    out.extend_from_slice(&crc32fast::hash(payload).to_le_bytes());
    out.extend_from_slice(payload);
    out
}

/// The whole record starting exactly at `at`, as (payload range), if the frame and CRC check.
fn record_at(bytes: &[u8], at: usize) -> Option<std::ops::Range<usize>> {
    let header = bytes.get(at..at + RECORD_HEADER)?;
    if &header[..4] != RECORD_MAGIC {
        return None;
    }
    let len = u32::from_le_bytes(header[4..8].try_into().ok()?) as usize;
    let crc = u32::from_le_bytes(header[8..12].try_into().ok()?);
    let payload = at + RECORD_HEADER..at + RECORD_HEADER + len;
    if len > MAX_RECORD_BYTES || payload.end > bytes.len() {
        return None;
    }
    (crc32fast::hash(&bytes[payload.clone()]) == crc).then_some(payload)
}

/// The next whole record at or after `from`: (where its frame starts, its payload).
fn next_record(bytes: &[u8], from: usize) -> Option<(usize, std::ops::Range<usize>)> {
    let mut at = from;
    while at + RECORD_HEADER <= bytes.len() {
        if let Some(payload) = record_at(bytes, at) {
            return Some((at, payload));
        }
        // The next place the magic appears (a false match inside a payload fails its CRC).
        at += 1 + bytes[at + 1..]
            .windows(RECORD_MAGIC.len())
            .position(|w| w == RECORD_MAGIC)?;
    }
    None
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
    format!("segment-{index:08}.rec")
}

/// Segment files: framed (`.rec`) and, from before framing, length-delimited (`.pb`).
fn segment_index(path: &Path) -> Option<(u64, bool)> {
    let name = path.file_name()?.to_str()?;
    let rest = name.strip_prefix("segment-")?;
    let (index, framed) = match (rest.strip_suffix(".rec"), rest.strip_suffix(".pb")) {
        (Some(index), _) => (index, true),
        (_, Some(index)) => (index, false),
        _ => return None,
    };
    Some((index.parse().ok()?, framed))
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
        let mut indices: Vec<(u64, bool, PathBuf)> = fs::read_dir(dir)
            .with_context(|| format!("listing {}", dir.display()))?
            .filter_map(|entry| entry.ok().map(|e| e.path()))
            .filter_map(|path| {
                let (index, framed) = segment_index(&path)?;
                Some((index, framed, path))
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
            next_segment: indices.last().map_or(0, |(i, _, _)| i + 1),
        };
        let mut recovery = Recovery::default();
        for (_, framed, path) in indices {
            let records = if framed {
                store.load_framed_segment(&path, &mut recovery)?
            } else {
                let (records, cut, invalid) = store.load_segment(&path)?;
                recovery.truncated_bytes += cut;
                recovery.invalid_records += invalid;
                records
            };
            recovery.segments += 1;
            recovery.records += records;
            store.segments.push_back(SegmentFile { path, records });
        }
        store.enforce_capacity()?;
        Ok((store, recovery))
    }

    /// Reads a framed segment, skipping damaged stretches and cutting a torn end; returns the
    /// records read (valid or not, as they count towards the segment's size).
    fn load_framed_segment(&mut self, path: &Path, recovery: &mut Recovery) -> Result<usize> {
        let bytes =
            fs::read(path).with_context(|| format!("reading replay segment {}", path.display()))?;
        let (mut at, mut records) = (0, 0);
        while let Some((start, payload)) = next_record(&bytes, at) {
            if start > at {
                recovery.skipped_spans += 1;
                recovery.skipped_bytes += (start - at) as u64;
                tracing::warn!(segment = %path.display(), offset = at, skipped_bytes = start - at, "damaged replay records skipped");
            }
            records += 1;
            match proto::Transition::decode(&bytes[payload.clone()])
                .map_err(|e| e.to_string())
                .and_then(|m| transition_of(&m).map_err(|e| e.to_string()))
            {
                Ok(t) => self.remember(t),
                Err(_) => recovery.invalid_records += 1,
            }
            at = payload.end;
        }
        if at < bytes.len() {
            // No whole record after `at`: a record torn by a crash, or damage up to the end.
            let cut = (bytes.len() - at) as u64;
            tracing::warn!(segment = %path.display(), kept_bytes = at, cut_bytes = cut, "replay segment ends without a whole record: cutting it");
            let file = OpenOptions::new()
                .write(true)
                .open(path)
                .with_context(|| format!("opening {} to cut it", path.display()))?;
            file.set_len(at as u64)
                .with_context(|| format!("cutting {}", path.display()))?;
            recovery.truncated_bytes += cut;
        }
        Ok(records)
    }

    /// Reads a length-delimited segment written before framing: the first bad record ends it.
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
            .write_all(&frame(&message.encode_to_vec()))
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

/// Splits the transitions of a robot with `motors` motors into training and held-out replay
/// buffers (whole 50-step chunks of an episode, one in `holdout_every`), each episode's steps in
/// order so segments form correctly. Another robot's transitions (a data folder kept from another
/// robot's run) are left out.
pub fn replay_buffers(
    transitions: &[CheckedTransition],
    holdout_every: u64,
    motors: usize,
) -> (ReplayBuffer, ReplayBuffer) {
    let mut order: Vec<&CheckedTransition> = transitions
        .iter()
        .filter(|t| t.motor_count() == motors)
        .collect();
    order.sort_by(|a, b| (&a.robot, a.episode, a.step).cmp(&(&b.robot, b.episode, b.step)));
    let state_dim = StateSet::Paper.dim(motors);
    let mut train = ReplayBuffer::new(state_dim, motors, motors);
    let mut holdout = ReplayBuffer::new(state_dim, motors, motors);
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
    use crate::sim::{EnvConfig, RobotEnv};
    use crate::test_robots::QUADRUPED_MOTORS;

    fn transitions(n: usize) -> Vec<proto::Transition> {
        let mut env = RobotEnv::new(EnvConfig::default()).unwrap();
        let mut obs = env.reset(3);
        let mut stamper = Stamper::new("test");
        (0..n as u64)
            .map(|step| {
                let action = [0.3 * ((step as f64) * 0.7).sin(); QUADRUPED_MOTORS];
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

    fn append_all(store: &mut ReplayStore, messages: &[proto::Transition]) {
        for m in messages {
            store.append(m, transition_of(m).unwrap()).unwrap();
        }
    }

    #[test]
    fn a_restart_loses_nothing_and_a_torn_record_is_cut() {
        let dir = tempfile::tempdir().unwrap();
        let messages = transitions(25);
        {
            let (mut store, recovery) = ReplayStore::open(dir.path(), 10, 1000).unwrap();
            assert_eq!(recovery, Recovery::default());
            append_all(&mut store, &messages);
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
        bytes.extend_from_slice(&frame(&messages[0].encode_to_vec())[..40]);
        fs::write(&last, &bytes).unwrap();
        let (store, recovery) = ReplayStore::open(dir.path(), 10, 1000).unwrap();
        assert_eq!((recovery.records, recovery.truncated_bytes), (25, 40));
        assert_eq!(fs::metadata(&last).unwrap().len() as usize, whole);
        assert_eq!(store.len(), 25);
    }

    #[test]
    fn a_damaged_record_is_skipped_and_the_records_after_it_are_kept() {
        let dir = tempfile::tempdir().unwrap();
        let messages = transitions(10);
        {
            let (mut store, _) = ReplayStore::open(dir.path(), 100, 1000).unwrap();
            append_all(&mut store, &messages);
        }
        let path = dir.path().join(segment_name(0));
        let mut bytes = fs::read(&path).unwrap();
        // Where each record starts (their lengths differ with the headers' varints).
        let starts: Vec<usize> = messages
            .iter()
            .scan(0, |at, m| {
                let start = *at;
                *at += frame(&m.encode_to_vec()).len();
                Some(start)
            })
            .collect();
        // A flipped bit inside record 3's payload, and record 6's frame header overwritten.
        bytes[starts[3] + RECORD_HEADER + 17] ^= 0x10;
        bytes[starts[6]..starts[6] + 6].copy_from_slice(b"\0\0\0\0\0\0");
        fs::write(&path, &bytes).unwrap();
        let (store, recovery) = ReplayStore::open(dir.path(), 100, 1000).unwrap();
        // Before framing, recovery cut the segment at record 3: 7 transitions lost.
        assert_eq!(
            (
                recovery.records,
                recovery.skipped_spans,
                recovery.truncated_bytes
            ),
            (8, 2, 0),
            "{recovery:?}"
        );
        let steps: Vec<u64> = store.snapshot().iter().map(|t| t.step).collect();
        assert_eq!(steps, [0, 1, 2, 4, 5, 7, 8, 9]);
        assert!(store
            .snapshot()
            .iter()
            .all(|t| *t == transition_of(&messages[t.step as usize]).unwrap()));
        assert_eq!(
            fs::metadata(&path).unwrap().len() as usize,
            bytes.len(),
            "only a torn end is cut"
        );
    }

    #[test]
    fn segments_written_before_framing_are_still_read() {
        let dir = tempfile::tempdir().unwrap();
        let messages = transitions(6);
        let legacy: Vec<u8> = messages[..4]
            .iter()
            .flat_map(|m| m.encode_length_delimited_to_vec())
            .collect();
        fs::write(dir.path().join("segment-00000000.pb"), legacy).unwrap();
        {
            let (mut store, recovery) = ReplayStore::open(dir.path(), 100, 1000).unwrap();
            assert_eq!((recovery.segments, recovery.records), (1, 4));
            append_all(&mut store, &messages[4..]);
        }
        assert!(
            dir.path().join(segment_name(1)).exists(),
            "new records go to a framed segment"
        );
        let (store, recovery) = ReplayStore::open(dir.path(), 100, 1000).unwrap();
        assert_eq!((recovery.segments, recovery.records), (2, 6));
        assert_eq!(
            store.snapshot(),
            messages
                .iter()
                .map(|m| transition_of(m).unwrap())
                .collect::<Vec<_>>()
        );
    }

    #[test]
    fn capacity_drops_the_oldest_segments() {
        let dir = tempfile::tempdir().unwrap();
        let messages = transitions(35);
        let (mut store, _) = ReplayStore::open(dir.path(), 10, 15).unwrap();
        append_all(&mut store, &messages);
        assert_eq!(store.len(), 15);
        let files = fs::read_dir(dir.path()).unwrap().count();
        assert_eq!(files, 2, "segments 2 and 3 hold the newest 15");
    }

    #[test]
    fn held_out_chunks_are_disjoint_from_training() {
        let messages = transitions(200);
        let checked: Vec<_> = messages.iter().map(|m| transition_of(m).unwrap()).collect();
        let (train, holdout) = replay_buffers(&checked, 2, QUADRUPED_MOTORS);
        assert_eq!(
            replay_buffers(&checked, 2, 12).0.len(),
            0,
            "another robot's transitions are left out"
        );
        assert_eq!(train.len() + holdout.len(), 200);
        assert_eq!((train.len(), holdout.len()), (100, 100));
    }
}
