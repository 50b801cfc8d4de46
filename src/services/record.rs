//! `hobble record` and `hobble replay`: the bus to an MCAP file and back (the file format is
//! `crate::record`). The recorder's zenoh callback only queues; a thread of its own writes, so a
//! slow disk drops (and counts) messages instead of stalling the session, and closes a chunk
//! every `flush_every` so that a killed recorder leaves a file readable up to that chunk.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, RecvTimeoutError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use zenoh::key_expr::KeyExpr;

use super::{runtime, shutdown_signal};
use crate::bus::codec::unix_ns;
use crate::bus::BusConfig;
use crate::record::{read_recording, McapRecorder, RecordCounts};

/// Messages waiting for the writer: ~20 s of 8 robots.
const RECORD_QUEUE: usize = 65_536;

#[derive(Debug, Clone)]
pub struct RecordOptions {
    pub out: PathBuf,
    /// A zenoh key expression: what to record.
    pub keys: String,
    /// Stop after this long (None: at Ctrl-C or SIGTERM).
    pub duration: Option<Duration>,
    /// How often the current chunk is closed and flushed to the file.
    pub flush_every: Duration,
}

/// What a recording wrote and refused.
#[derive(Debug, Clone, Default)]
pub struct RecordReport {
    pub counts: RecordCounts,
    /// Messages the writer could not keep up with (the queue was full).
    pub dropped: u64,
    /// The write error that ended the recording early (a full disk), if any.
    pub write_error: Option<String>,
}

impl RecordReport {
    pub fn print(&self, out: &std::path::Path) {
        println!(
            "recorded {} messages on {} keys to {}",
            self.counts.written,
            self.counts.per_key.len(),
            out.display()
        );
        for (key, n) in &self.counts.per_key {
            println!("  {key}: {n}");
        }
        println!(
            "not recorded: {} on keys that carry no hobble message, {} that did not decode, {} beyond the channel limit, {} dropped by a full queue",
            self.counts.unknown_key,
            self.counts.undecodable,
            self.counts.too_many_channels,
            self.dropped
        );
    }
}

pub fn record(bus: &BusConfig, options: RecordOptions) -> Result<RecordReport> {
    KeyExpr::new(options.keys.clone())
        .map_err(|e| anyhow!("--keys {}: not a key expression: {e}", options.keys))?;
    if let Some(parent) = options.out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    let file = File::create(&options.out)
        .with_context(|| format!("creating the recording {}", options.out.display()))?;
    let mut recorder = McapRecorder::new(BufWriter::new(file))
        .with_context(|| format!("starting the recording {}", options.out.display()))?;
    let (queue, pending) = sync_channel::<(String, Vec<u8>, u64)>(RECORD_QUEUE);
    let dropped = Arc::new(AtomicU64::new(0));
    let flush_every = options.flush_every;
    let writer = std::thread::Builder::new()
        .name("mcap-writer".into())
        .spawn(move || -> (McapRecorder<BufWriter<File>>, Option<String>) {
            let mut flushed = Instant::now();
            loop {
                let outcome = match pending.recv_timeout(flush_every) {
                    Ok((key, payload, received)) => recorder.record(&key, &payload, received),
                    Err(RecvTimeoutError::Timeout) => Ok(()),
                    Err(RecvTimeoutError::Disconnected) => return (recorder, None),
                };
                let outcome = outcome.and_then(|_| {
                    if flushed.elapsed() >= flush_every {
                        flushed = Instant::now();
                        recorder.flush()
                    } else {
                        Ok(())
                    }
                });
                if let Err(e) = outcome {
                    tracing::error!(error = %e, "the recording failed; messages from now on are not recorded");
                    return (recorder, Some(e.to_string()));
                }
            }
        })
        .context("starting the writer thread")?;
    runtime()?.block_on(async {
        let session = bus.open().await?;
        let subscriber = {
            let dropped = dropped.clone();
            session
                .declare_subscriber(options.keys.clone())
                .callback(move |sample| {
                    let message = (
                        sample.key_expr().as_str().to_string(),
                        sample.payload().to_bytes().into_owned(),
                        unix_ns().max(0) as u64,
                    );
                    // A writer that stopped (a failed file) or lags: counted, never waited for.
                    if queue.try_send(message).is_err() {
                        dropped.fetch_add(1, Ordering::Relaxed);
                    }
                })
                .await
                .map_err(|e| anyhow!("subscribing to {}: {e}", options.keys))?
        };
        tracing::info!(keys = %options.keys, out = %options.out.display(), "recording");
        match options.duration {
            Some(duration) => {
                tokio::select! {
                    _ = tokio::time::sleep(duration) => {}
                    _ = shutdown_signal() => {}
                }
            }
            None => shutdown_signal().await,
        }
        // Dropping the subscriber drops its callback and with it the queue's sender.
        subscriber
            .undeclare()
            .await
            .map_err(|e| anyhow!("unsubscribing: {e}"))?;
        session.close().await.map_err(|e| anyhow!("{e}"))?;
        anyhow::Ok(())
    })?;
    let (recorder, write_error) = writer
        .join()
        .map_err(|_| anyhow!("the recording's writer thread panicked"))?;
    let mut report = RecordReport {
        counts: recorder.counts().clone(),
        dropped: dropped.load(Ordering::Relaxed),
        write_error,
    };
    if report.write_error.is_none() {
        let (counts, out) = recorder
            .finish()
            .with_context(|| format!("finishing {}", options.out.display()))?;
        report.counts = counts;
        let file = out
            .into_inner()
            .map_err(|e| anyhow!("flushing {}: {e}", options.out.display()))?;
        file.sync_all()
            .with_context(|| format!("syncing {}", options.out.display()))?;
    }
    Ok(report)
}

#[derive(Debug, Clone)]
pub struct ReplayOptions {
    pub file: PathBuf,
    /// Playback speed: 2.0 plays twice as fast as recorded.
    pub speed: f64,
    /// Only keys that intersect this key expression.
    pub keys: String,
    /// Wait this long after opening the session before the first message, so that subscribers
    /// on the bus have discovered the new publisher (zenoh drops what no route leads to yet).
    pub delay: Duration,
}

/// Messages republished, per key.
pub type ReplayReport = BTreeMap<String, u64>;

/// Republishes a recording with its original timing (log times, scaled by `speed`).
pub fn replay(bus: &BusConfig, options: ReplayOptions) -> Result<ReplayReport> {
    if !(options.speed.is_finite() && options.speed > 0.0) {
        bail!("--speed must be a positive number, not {}", options.speed);
    }
    let filter = KeyExpr::new(options.keys.clone())
        .map_err(|e| anyhow!("--keys {}: not a key expression: {e}", options.keys))?;
    let bytes = std::fs::read(&options.file)
        .with_context(|| format!("reading {}", options.file.display()))?;
    let recording = read_recording(&bytes).with_context(|| {
        format!(
            "{} is not a readable MCAP recording",
            options.file.display()
        )
    })?;
    if let Some(reason) = &recording.truncated {
        tracing::warn!(file = %options.file.display(), reason, messages = recording.messages.len(), "the recording ends early (a recorder killed mid-run?): replaying what it holds");
    }
    let mut selected = Vec::new();
    for message in recording.messages {
        let key = KeyExpr::new(message.key.clone()).map_err(|e| {
            anyhow!(
                "{}: recorded key {}: {e}",
                options.file.display(),
                message.key
            )
        })?;
        if filter.intersects(&key) {
            selected.push((key, message));
        }
    }
    let mut report = ReplayReport::new();
    runtime()?.block_on(async {
        let session = bus.open().await?;
        let Some(first) = selected.first().map(|(_, m)| m.log_time_ns) else {
            return anyhow::Ok(());
        };
        tokio::time::sleep(options.delay).await;
        let start = tokio::time::Instant::now();
        for (key, message) in selected {
            let offset = message.log_time_ns.saturating_sub(first) as f64 / 1e9 / options.speed;
            tokio::time::sleep_until(start + Duration::from_secs_f64(offset)).await;
            session
                .put(&key, message.payload)
                .await
                .map_err(|e| anyhow!("publishing on {key}: {e}"))?;
            *report.entry(message.key).or_insert(0) += 1;
        }
        // Let the last samples leave before the session closes.
        tokio::time::sleep(Duration::from_millis(300)).await;
        session.close().await.map_err(|e| anyhow!("{e}"))?;
        anyhow::Ok(())
    })?;
    Ok(report)
}
