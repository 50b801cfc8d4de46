//! `hobble bench load`: N sims in lockstep, driven by scripted actions (the trot, answered the
//! moment each state arrives), feed one model-server as fast as they step, while one robot runs
//! in real time with its planner. Reported: the model-server's ingestion rate and latency, that
//! every transition the sims published was stored, the real-time robot's action rate and jitter,
//! and each service's resident memory after the warm-up and at the end (a soak: `--minutes 30`).

use std::collections::{BTreeMap, HashMap};
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};
use prost::Message;
use serde::Serialize;
use zenoh::Wait;

use super::services::{interval_jitter_ms, quantile};
use crate::bus::{decode, keys, proto, Stamper};
use crate::services::launch::{Ports, ServiceProcess, MODEL_SERVER, PLANNER, SIM};
use crate::services::replay_store::ReplayStore;
use crate::sim::Gait;

#[derive(Debug, Clone)]
pub struct LoadOptions {
    pub binary: PathBuf,
    pub checkpoint: PathBuf,
    pub sims: usize,
    pub duration: Duration,
    pub warm_up: Duration,
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct LoadReport {
    pub seconds: f64,
    pub lockstep_sims: usize,
    /// Transitions on disk at the end, in how many episodes, and the steps missing inside
    /// them (counted by episode step between each episode's first and last stored step:
    /// published, never stored).
    pub transitions_stored: f64,
    pub stored_episodes: u64,
    pub transitions_dropped_by_sims: f64,
    pub transitions_dropped_by_server: f64,
    pub transitions_lost: f64,
    pub ingest_per_s: f64,
    /// The sim's publish stamp -> written by the model-server.
    pub ingest_latency_ms_p50: f64,
    pub ingest_latency_ms_p99: f64,
    /// Lockstep steps per second, over all lockstep sims.
    pub lockstep_steps_per_s: f64,
    /// The real-time robot: actions per second at the probe (25 is the target), |interval -
    /// period| at the probe, the planner's own control-period error, its missed deadlines.
    pub realtime_actions_per_s: f64,
    pub action_jitter_ms_p50: f64,
    pub action_jitter_ms_p99: f64,
    pub control_jitter_ms_p99: f64,
    pub deadline_misses: f64,
    pub watchdog_trips: f64,
    /// Resident memory (MiB) after the warm-up and at the end, per service.
    pub rss_mib_start: HashMap<String, f64>,
    pub rss_mib_end: HashMap<String, f64>,
    /// Replay capacity: the model-server's memory is flat only once it is full.
    pub replay_transitions_end: f64,
}

fn rss_mib(pid: u32) -> f64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|status| {
            status
                .lines()
                .find_map(|l| l.strip_prefix("VmRSS:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse::<f64>().ok())
        })
        .map_or(f64::NAN, |kb| kb / 1024.0)
}

/// What the load bench watches: every service's newest stats and the real-time robot's action
/// arrivals. (The test probe keeps every message; at thousands a second over a soak that is
/// gigabytes.)
#[derive(Default)]
struct Watched {
    stats: BTreeMap<String, proto::ServiceStats>,
    actions: Vec<Instant>,
}

impl Watched {
    fn counter(&self, instance: &str, name: &str) -> f64 {
        self.stats
            .get(instance)
            .and_then(|s| s.counters.get(name))
            .map_or(0.0, |&v| v as f64)
    }

    fn gauge(&self, instance: &str, name: &str) -> f64 {
        super::services::gauge(self.stats.get(instance), name)
    }
}

struct Watch {
    watched: Arc<Mutex<Watched>>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Watch {
    async fn open(session: &zenoh::Session, robot: &str) -> Result<Self> {
        let watched = Arc::new(Mutex::new(Watched::default()));
        let stats = {
            let watched = watched.clone();
            session
                .declare_subscriber(keys::ALL_STATS)
                .callback(move |sample| {
                    let key = sample.key_expr().as_str();
                    if let (Ok(m), Some(instance)) = (
                        decode::<proto::ServiceStats>(&sample.payload().to_bytes()),
                        keys::robot_of(key),
                    ) {
                        let mut w = watched.lock().unwrap_or_else(|p| p.into_inner());
                        w.stats.insert(instance.to_string(), m);
                    }
                })
                .await
                .map_err(|e| anyhow!("subscribing to stats: {e}"))?
        };
        let actions = {
            let watched = watched.clone();
            session
                .declare_subscriber(keys::action(robot))
                .callback(move |_| {
                    let mut w = watched.lock().unwrap_or_else(|p| p.into_inner());
                    w.actions.push(Instant::now());
                })
                .await
                .map_err(|e| anyhow!("subscribing to actions: {e}"))?
        };
        Ok(Self {
            watched,
            _subscribers: vec![stats, actions],
        })
    }

    fn get(&self) -> std::sync::MutexGuard<'_, Watched> {
        self.watched.lock().unwrap_or_else(|p| p.into_inner())
    }
}

pub fn run(options: &LoadOptions) -> Result<LoadReport> {
    let dir = tempfile::tempdir().context("creating a scratch folder")?;
    let ports = Ports::free()?;
    let data = dir.path().join("model-server");
    let utf8 = |p: &std::path::Path| p.to_str().map(String::from).context("path is not UTF-8");
    let (data, checkpoint) = (utf8(&data)?, utf8(&options.checkpoint)?);
    let spawn = |name: &str, slot: Option<usize>, args: &[&str]| match slot {
        Some(slot) => ServiceProcess::spawn(&options.binary, name, &ports, slot, dir.path(), args),
        None => ServiceProcess::spawn_connecting(&options.binary, name, &ports, dir.path(), args),
    };
    // Ingestion only: no retrain competes for the cores.
    let server = spawn(
        "model-server",
        Some(MODEL_SERVER),
        &[
            "model-server",
            "--data-dir",
            &data,
            "--checkpoint",
            &checkpoint,
            "--min-transitions",
            "1000000000",
        ],
    )?;
    let sim = spawn("sim-r0", Some(SIM), &["sim", "--robot", "r0"])?;
    let planner = spawn("planner-r0", Some(PLANNER), &["planner", "--robot", "r0"])?;
    let robots: Vec<String> = (0..options.sims).map(|i| format!("load{i}")).collect();
    // zenoh peers do not route for each other: each extra sim listens on a port of its own,
    // which the bench's session connects to (the sim itself connects to the three services).
    let extra = Ports::free_many(robots.len())?;
    let mut lockstep = Vec::new();
    for (robot, port) in robots.iter().zip(&extra) {
        let listen = format!("tcp/127.0.0.1:{port}");
        lockstep.push(spawn(
            &format!("sim-{robot}"),
            None,
            &[
                "sim", "--robot", robot, "--clock", "lockstep", "--listen", &listen,
            ],
        )?);
    }
    let mut bus = ports.client();
    bus.connect
        .extend(extra.iter().map(|p| format!("tcp/127.0.0.1:{p}")));
    let mut services: Vec<ServiceProcess> = vec![server, sim, planner];
    services.extend(lockstep);
    let runtime = crate::services::runtime()?;
    let replay = dir.path().join("model-server").join("replay");
    runtime.block_on(measure(options, &bus, &robots, &mut services, &replay))
}

/// Answers every lockstep robot's state with the trot's action for its episode step.
async fn scripted_driver(
    session: &zenoh::Session,
    robots: &[String],
) -> Result<zenoh::pubsub::Subscriber<()>> {
    let mut publishers = HashMap::new();
    for robot in robots {
        let publisher = session
            .declare_publisher(keys::action(robot))
            .await
            .map_err(|e| anyhow!("declaring the action publisher of {robot}: {e}"))?;
        publishers.insert(robot.clone(), (publisher, Stamper::new("bench-load")));
    }
    let publishers = Mutex::new(publishers);
    let gait = Gait::for_robot(&crate::robot::RobotDescription::quadruped()?, 0.04)?;
    session
        .declare_subscriber(keys::ALL_STATES)
        .callback(move |sample| {
            let Some(robot) = keys::robot_of(sample.key_expr().as_str()) else {
                return;
            };
            let mut publishers = publishers.lock().unwrap_or_else(|p| p.into_inner());
            let Some((publisher, stamper)) = publishers.get_mut(robot) else {
                return;
            };
            let Ok(state) = decode::<proto::State>(&sample.payload().to_bytes()) else {
                return;
            };
            let sequence = state.header.as_ref().map_or(0, |h| h.sequence);
            let action = proto::Action {
                header: Some(stamper.header()),
                robot_id: robot.to_string(),
                state_sequence: sequence,
                commands: gait.action_at(state.episode_step).to_vec(),
                model_version: 0,
                plan_state_sequence: sequence,
            };
            let _ = publisher.put(action.encode_to_vec()).wait();
        })
        .await
        .map_err(|e| anyhow!("subscribing to states: {e}"))
}

async fn measure(
    options: &LoadOptions,
    bus: &crate::bus::BusConfig,
    robots: &[String],
    services: &mut [ServiceProcess],
    replay: &std::path::Path,
) -> Result<LoadReport> {
    let session = bus.open().await?;
    let watch = Watch::open(&session, "r0").await?;
    let _driver = scripted_driver(&session, robots).await?;
    let deadline = Instant::now() + Duration::from_secs(120);
    loop {
        {
            let w = watch.get();
            if w.actions.len() >= 25
                && robots
                    .iter()
                    .all(|r| w.counter(&format!("sim-{r}"), "steps") > 0.0)
            {
                break;
            }
        }
        for s in services.iter_mut() {
            s.check_running()?;
        }
        if Instant::now() > deadline {
            bail!("the services did not all start within 120 s");
        }
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    // Warm-up: the replay reaches its capacity (100,000 transitions by default: ~20 s at this
    // rate) and caches settle; memory is read from here, so that a flat figure means no leak.
    tokio::time::sleep(options.warm_up).await;
    let mut report = LoadReport {
        lockstep_sims: robots.len(),
        ..LoadReport::default()
    };
    for s in services.iter() {
        report
            .rss_mib_start
            .insert(s.name.clone(), rss_mib(s.pid()));
    }
    let lockstep_steps = |w: &Watched| -> f64 {
        robots
            .iter()
            .map(|r| w.counter(&format!("sim-{r}"), "steps"))
            .sum()
    };
    let (stored_at_start, steps_at_start) = {
        let mut w = watch.get();
        w.actions.clear();
        (
            w.counter("model-server", "transitions_stored"),
            lockstep_steps(&w),
        )
    };
    let began = Instant::now();
    while began.elapsed() < options.duration {
        tokio::time::sleep(Duration::from_secs(1)).await;
        for s in services.iter_mut() {
            s.check_running()?;
        }
    }
    let measured = began.elapsed().as_secs_f64();
    for s in services.iter() {
        report.rss_mib_end.insert(s.name.clone(), rss_mib(s.pid()));
    }
    {
        let w = watch.get();
        report.realtime_actions_per_s = w.actions.len() as f64 / measured;
        let jitter = interval_jitter_ms(&w.actions, 40.0);
        report.action_jitter_ms_p50 = quantile(&jitter, 0.5);
        report.action_jitter_ms_p99 = quantile(&jitter, 0.99);
        report.control_jitter_ms_p99 = w.gauge("planner-r0", "control_jitter_ms_p99");
        report.deadline_misses = w.counter("planner-r0", "deadline_misses");
        report.watchdog_trips = w.counter("sim-r0", "watchdog_trips");
        report.ingest_latency_ms_p50 = w.gauge("model-server", "ingest_latency_ms_p50");
        report.ingest_latency_ms_p99 = w.gauge("model-server", "ingest_latency_ms_p99");
        report.ingest_per_s =
            (w.counter("model-server", "transitions_stored") - stored_at_start) / measured;
        report.lockstep_steps_per_s = (lockstep_steps(&w) - steps_at_start) / measured;
    }
    report.seconds = measured;

    // Stop the sims (a hard kill), give the model-server a moment for what is queued, then
    // stop it too and count on disk: every step of every episode a sim published must be
    // there, from step 0 to the episode's last stored step (the sims' tails, published as they
    // died, may be absent: never acknowledged).
    for s in services.iter_mut().skip(1) {
        s.kill()?;
    }
    tokio::time::sleep(Duration::from_secs(3)).await;
    {
        let w = watch.get();
        report.transitions_dropped_by_sims = std::iter::once("sim-r0".to_string())
            .chain(robots.iter().map(|r| format!("sim-{r}")))
            .map(|s| w.counter(&s, "transitions_dropped"))
            .sum();
        report.transitions_dropped_by_server = w.counter("model-server", "transitions_dropped");
        report.replay_transitions_end = w.gauge("model-server", "replay_transitions");
    }
    services[0].kill()?;
    count_on_disk(replay, &mut report)?;
    Ok(report)
}

/// Steps missing inside the stored episodes (and whole episodes missing between stored ones):
/// transitions that were published, received and lost.
fn count_on_disk(replay: &std::path::Path, report: &mut LoadReport) -> Result<()> {
    let (store, _) = ReplayStore::open(replay, 1000, usize::MAX)
        .with_context(|| format!("opening {}", replay.display()))?;
    // Per episode: (stored, first step, last step). The replay's capacity deletes its oldest
    // segments, which cuts episodes from the front only: count gaps between first and last.
    let mut steps: BTreeMap<(String, u64), (u64, u64, u64)> = BTreeMap::new();
    for t in store.snapshot() {
        let entry = steps
            .entry((t.robot.clone(), t.episode))
            .or_insert((0, t.step, t.step));
        entry.0 += 1;
        entry.1 = entry.1.min(t.step);
        entry.2 = entry.2.max(t.step);
    }
    report.transitions_stored = store.len() as f64;
    report.stored_episodes = steps.len() as u64;
    report.transitions_lost = steps
        .values()
        .map(|&(count, first, last)| (last - first + 1).saturating_sub(count))
        .sum::<u64>() as f64;
    Ok(())
}
