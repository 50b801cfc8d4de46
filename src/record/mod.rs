//! Recordings of the bus as MCAP files (the log format of Foxglove and ROS 2): one channel per
//! key, every message's protobuf payload as it travelled, with proto/'s FileDescriptorSet as the
//! schema, so that any MCAP reader decodes every message from the file alone. Log time is the
//! time the recorder received the message, publish time the sender's header stamp.
//!
//! This module is the file format only; `services::record` subscribes and replays on the bus.

use std::collections::{BTreeMap, HashMap};
use std::io::{Seek, Write};

use crate::bus::codec::{decode, Versioned};
use crate::bus::{keys, proto, BusError};

/// Channels a recording may hold: a hostile sender inventing keys cannot grow it without bound
/// (8 robots use ~70; the rest are counted as refused).
pub const MAX_CHANNELS: usize = 4096;
/// Messages per MCAP chunk before it is closed (~1 s of one robot): a recorder killed mid-run
/// leaves a file readable up to its last closed chunk.
const CHUNK_BYTES: u64 = 256 * 1024;

#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("writing the MCAP file: {0}")]
    Write(#[from] mcap::McapError),
    #[error("reading the MCAP file: {0}")]
    Read(String),
}

/// What a recording refused, by reason: nothing is dropped silently.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct RecordCounts {
    pub written: u64,
    /// Keys that carry no hobble message (not recorded).
    pub unknown_key: u64,
    /// Payloads that do not decode as their key's message (not recorded: a reader could not
    /// decode them either).
    pub undecodable: u64,
    /// Messages on new keys beyond [`MAX_CHANNELS`].
    pub too_many_channels: u64,
    /// Per key, messages written.
    pub per_key: BTreeMap<String, u64>,
}

/// The payload's header stamp if it decodes as `message_type` (a `hobble.v1.*` name).
pub fn check_payload(message_type: &str, payload: &[u8]) -> Result<i64, BusError> {
    fn stamp<M: Versioned>(payload: &[u8]) -> Result<i64, BusError> {
        let message: M = decode(payload)?;
        Ok(message.header().map_or(0, |h| h.stamp_unix_ns))
    }
    match message_type {
        "hobble.v1.State" => stamp::<proto::State>(payload),
        "hobble.v1.Action" => stamp::<proto::Action>(payload),
        "hobble.v1.Transition" => stamp::<proto::Transition>(payload),
        "hobble.v1.DamageEvent" => stamp::<proto::DamageEvent>(payload),
        "hobble.v1.DamageEstimate" => stamp::<proto::DamageEstimate>(payload),
        "hobble.v1.FaultCommand" => stamp::<proto::FaultCommand>(payload),
        "hobble.v1.RewardSpec" => stamp::<proto::RewardSpec>(payload),
        "hobble.v1.ModelUpdate" => stamp::<proto::ModelUpdate>(payload),
        "hobble.v1.ServiceStats" => stamp::<proto::ServiceStats>(payload),
        other => Err(BusError::Invalid(format!("no message type {other}"))),
    }
}

/// Writes bus messages to an MCAP file.
pub struct McapRecorder<W: Write + Seek> {
    writer: mcap::Writer<W>,
    /// Schema id per message type, added on first use.
    schemas: HashMap<&'static str, u16>,
    /// (channel id, next sequence) per key.
    channels: HashMap<String, (u16, u32)>,
    counts: RecordCounts,
}

impl<W: Write + Seek> McapRecorder<W> {
    pub fn new(out: W) -> Result<Self, RecordError> {
        let options = mcap::WriteOptions::new()
            .compression(None)
            .chunk_size(Some(CHUNK_BYTES))
            .profile("")
            .library(concat!("hobble ", env!("CARGO_PKG_VERSION")));
        Ok(Self {
            writer: options.create(out)?,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            counts: RecordCounts::default(),
        })
    }

    /// Records one message seen on `key` at `received_ns` (unix ns). A message that is not
    /// hobble's, does not decode, or would open one channel too many is counted, not written;
    /// only a failing file is an error.
    pub fn record(
        &mut self,
        key: &str,
        payload: &[u8],
        received_ns: u64,
    ) -> Result<(), RecordError> {
        let Some(message_type) = keys::message_type(key) else {
            self.counts.unknown_key += 1;
            return Ok(());
        };
        let Ok(stamp) = check_payload(message_type, payload) else {
            self.counts.undecodable += 1;
            return Ok(());
        };
        let (channel, sequence) = match self.channels.get_mut(key) {
            Some(entry) => entry,
            None => {
                if self.channels.len() >= MAX_CHANNELS {
                    self.counts.too_many_channels += 1;
                    return Ok(());
                }
                let schema = match self.schemas.get(message_type) {
                    Some(&id) => id,
                    None => {
                        let id = self.writer.add_schema(
                            message_type,
                            "protobuf",
                            proto::FILE_DESCRIPTOR_SET,
                        )?;
                        self.schemas.insert(message_type, id);
                        id
                    }
                };
                let id = self
                    .writer
                    .add_channel(schema, key, "protobuf", &BTreeMap::new())?;
                self.channels.entry(key.to_string()).or_insert((id, 0))
            }
        };
        let header = mcap::records::MessageHeader {
            channel_id: *channel,
            sequence: *sequence,
            log_time: received_ns,
            publish_time: u64::try_from(stamp).unwrap_or(received_ns),
        };
        *sequence = sequence.wrapping_add(1);
        self.writer.write_to_known_channel(&header, payload)?;
        self.counts.written += 1;
        *self.counts.per_key.entry(key.to_string()).or_insert(0) += 1;
        Ok(())
    }

    /// Closes the current chunk and flushes it: everything recorded so far survives a kill.
    pub fn flush(&mut self) -> Result<(), RecordError> {
        Ok(self.writer.flush()?)
    }

    pub fn counts(&self) -> &RecordCounts {
        &self.counts
    }

    /// Writes the summary and footer (indexes, statistics); returns what was recorded and the
    /// output (a file to fsync, a buffer to read).
    pub fn finish(mut self) -> Result<(RecordCounts, W), RecordError> {
        self.writer.finish()?;
        Ok((self.counts, self.writer.into_inner()))
    }
}

/// One message read back from a recording.
#[derive(Debug, Clone, PartialEq)]
pub struct RecordedMessage {
    pub key: String,
    /// The channel's schema name (`hobble.v1.*`).
    pub message_type: String,
    pub log_time_ns: u64,
    pub publish_time_ns: u64,
    pub payload: Vec<u8>,
}

/// A recording read back, in file order (the recorder's receive order).
#[derive(Debug, Clone, Default)]
pub struct Recording {
    pub messages: Vec<RecordedMessage>,
    /// The file ended before its footer (a recorder killed mid-run): `messages` holds everything
    /// up to the last whole chunk.
    pub truncated: Option<String>,
}

/// Reads every message of an MCAP file. A file cut short (a killed recorder) yields what its
/// whole chunks hold and says so in `truncated`; a file that is not MCAP at all is an error.
pub fn read_recording(bytes: &[u8]) -> Result<Recording, RecordError> {
    let stream = mcap::MessageStream::new(bytes).map_err(|e| RecordError::Read(e.to_string()))?;
    let mut recording = Recording::default();
    for message in stream {
        match message {
            Ok(message) => recording.messages.push(RecordedMessage {
                key: message.channel.topic.clone(),
                message_type: message
                    .channel
                    .schema
                    .as_ref()
                    .map_or(String::new(), |s| s.name.clone()),
                log_time_ns: message.log_time,
                publish_time_ns: message.publish_time,
                payload: message.data.into_owned(),
            }),
            Err(e) => {
                if recording.messages.is_empty() {
                    return Err(RecordError::Read(e.to_string()));
                }
                recording.truncated = Some(e.to_string());
                break;
            }
        }
    }
    Ok(recording)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::codec::{state_message, StateMeta};
    use crate::bus::Stamper;
    use crate::sim::{EnvConfig, RobotEnv};
    use prost::Message;

    fn states(n: u64) -> Vec<Vec<u8>> {
        let mut env = RobotEnv::new(EnvConfig::default()).unwrap();
        let observation = env.reset(1);
        let mut stamper = Stamper::new("sim-r0");
        (0..n)
            .map(|step| {
                let meta = StateMeta {
                    sim_time_s: step as f64 * 0.04,
                    episode: 1,
                    episode_step: step,
                    fallen: false,
                };
                state_message(stamper.header(), "r0", &observation, meta).encode_to_vec()
            })
            .collect()
    }

    #[test]
    fn a_recording_reads_back_every_message_with_its_key_type_and_times() {
        let mut recorder = McapRecorder::new(std::io::Cursor::new(Vec::new())).unwrap();
        let payloads = states(50);
        for (i, payload) in payloads.iter().enumerate() {
            recorder
                .record("hobble/r0/state", payload, 1_000 + i as u64)
                .unwrap();
        }
        // Counted, not written: a key no hobble message travels on, garbage on a known key.
        recorder.record("elsewhere/x", &payloads[0], 5).unwrap();
        recorder
            .record("hobble/r0/action", &[0xff, 0x01, 0x02], 6)
            .unwrap();
        recorder.record("hobble/r0/state", &[], 7).unwrap();
        let counts = recorder.counts().clone();
        assert_eq!(
            (counts.written, counts.unknown_key, counts.undecodable),
            (50, 1, 2)
        );
        assert_eq!(counts.per_key["hobble/r0/state"], 50);
        let (finished, out) = recorder.finish().unwrap();
        assert_eq!(finished, counts);
        let bytes = out.into_inner();
        let recording = read_recording(&bytes).unwrap();
        assert!(recording.truncated.is_none());
        assert_eq!(recording.messages.len(), 50);
        for (i, message) in recording.messages.iter().enumerate() {
            assert_eq!(message.key, "hobble/r0/state");
            assert_eq!(message.message_type, "hobble.v1.State");
            assert_eq!(message.log_time_ns, 1_000 + i as u64);
            assert_eq!(message.payload, payloads[i]);
            let state: proto::State = decode(&message.payload).unwrap();
            assert_eq!(
                message.publish_time_ns,
                state.header.unwrap().stamp_unix_ns as u64
            );
        }
    }

    #[test]
    fn a_recording_cut_short_reads_up_to_its_last_whole_chunk() {
        let mut recorder = McapRecorder::new(std::io::Cursor::new(Vec::new())).unwrap();
        let payloads = states(30);
        for payload in &payloads[..20] {
            recorder.record("hobble/r0/state", payload, 1).unwrap();
        }
        recorder.flush().unwrap();
        for payload in &payloads[20..] {
            recorder.record("hobble/r0/state", payload, 2).unwrap();
        }
        // Killed: no finish, and the last chunk half written.
        let mut bytes = recorder.writer.into_inner().into_inner();
        let flushed = bytes.len();
        bytes.extend_from_slice(&[0x06, 0x40, 0x00]);
        let recording = read_recording(&bytes).unwrap();
        assert_eq!(recording.messages.len(), 20, "flushed at {flushed}");
        assert!(recording.truncated.is_some());
        assert!(read_recording(b"not an mcap file").is_err());
    }

    #[test]
    fn every_recorded_key_names_a_schema_in_the_descriptor_set() {
        let set = prost_types_free_names(proto::FILE_DESCRIPTOR_SET);
        for key in [
            "hobble/r0/state",
            "hobble/r0/action",
            "hobble/r0/transition",
            "hobble/r0/damage",
            "hobble/r0/damage_estimate",
            "hobble/r0/fault",
            "hobble/r0/reward",
            "hobble/model/update",
            "hobble/service/sim-r0/stats",
        ] {
            let name = keys::message_type(key).unwrap();
            let short = name.strip_prefix("hobble.v1.").unwrap();
            assert!(
                set.contains(&short.to_string()),
                "{name} missing from the descriptor set"
            );
        }
    }

    /// Message names in an encoded FileDescriptorSet, read by hand (prost-types is a build-time
    /// dependency only): field 1 of the set is a file, field 4 of a file a message, field 1 of a
    /// message its name.
    fn prost_types_free_names(set: &[u8]) -> Vec<String> {
        fn fields(mut bytes: &[u8]) -> Vec<(u64, &[u8])> {
            let mut out = Vec::new();
            while !bytes.is_empty() {
                let key = prost::encoding::decode_varint(&mut bytes).unwrap();
                match key & 7 {
                    0 => {
                        prost::encoding::decode_varint(&mut bytes).unwrap();
                    }
                    2 => {
                        let len = prost::encoding::decode_varint(&mut bytes).unwrap() as usize;
                        out.push((key >> 3, &bytes[..len]));
                        bytes = &bytes[len..];
                    }
                    1 => bytes = &bytes[8..],
                    5 => bytes = &bytes[4..],
                    other => panic!("wire type {other}"),
                }
            }
            out
        }
        let mut names = Vec::new();
        for (_, file) in fields(set).into_iter().filter(|(f, _)| *f == 1) {
            for (_, message) in fields(file).into_iter().filter(|(f, _)| *f == 4) {
                for (_, name) in fields(message).into_iter().filter(|(f, _)| *f == 1) {
                    names.push(String::from_utf8(name.to_vec()).unwrap());
                }
            }
        }
        names
    }
}
