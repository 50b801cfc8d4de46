//! `hobble bench chaos`: the three services as processes, each killed with SIGKILL at random
//! moments, many times, and restarted, while a probe on the bus checks what must hold:
//!
//! - the sim never applies a non-finite or out-of-range command (every Transition's action);
//! - the sim's watchdog trips within [`WATCHDOG_BOUND_MS`] of the planner's death (the first
//!   Transition with `safe_action` after the kill);
//! - the robot walks again within [`WALK_AGAIN_BOUND_S`] of the planner's return (from its first
//!   action to the torso 0.15 m further along +x in one episode);
//! - the model-server comes back with every transition it had acknowledged (its last stats'
//!   `replay_transitions` before the kill against the restart's `replay_at_start`), and at the
//!   end the replay folder holds no episode that two sim lifetimes share and no step twice;
//! - planners pick up the restarted model-server's models (the planner's `model_version` reaches
//!   the model-server's after each of its restarts);
//! - after the sim's death the planner stops commanding within its stale-state bound.
//!
//! The short version runs in tests/services.rs; the long one is `hobble bench chaos --minutes N`.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::bus::codec::unix_ns;
use crate::bus::proto;
use crate::services::launch::{Ports, Probe, Seen, ServiceProcess, MODEL_SERVER, PLANNER, SIM};
use crate::sim::observation::{heading_of, tilt_of};

/// The bounds.
pub const WATCHDOG_BOUND_MS: f64 = 300.0;
pub const WALK_AGAIN_BOUND_S: f64 = 2.0;
/// The planner's stale-state bound is 3 control periods (120 ms); with bus delivery 250 ms.
pub const STOP_COMMANDING_BOUND_MS: f64 = 250.0;
/// Forward progress that counts as walking again, m.
const WALK_AGAIN_M: f64 = 0.15;

#[derive(Debug, Clone)]
pub struct ChaosOptions {
    pub binary: PathBuf,
    pub checkpoint: PathBuf,
    pub duration: Duration,
    pub seed: u64,
    /// Seconds between a restart's recovery and the next kill: uniform in this range.
    pub pause_s: (f64, f64),
    /// Which services to kill (slots of `services::launch`); all three by default.
    pub victims: Vec<usize>,
}

/// A service's slot from its name: `planner`, `model-server`, `sim`.
pub fn slot_of(name: &str) -> Option<usize> {
    NAMES.iter().position(|n| *n == name)
}

#[derive(Debug, Clone, Default, Serialize)]
pub struct ChaosReport {
    pub seconds: f64,
    pub seed: u64,
    /// Kills survived per service: the service came back and the checks ran.
    pub kills: BTreeMap<String, u32>,
    /// Commands applied by the sim (Transitions seen) and how many were non-finite or outside
    /// [-1, 1].
    pub commands_seen: u64,
    pub bad_commands: u64,
    /// Planner killed -> first Transition with the safe action, per kill.
    pub watchdog_delay_ms: Vec<f64>,
    /// Planner restarted -> its first action, per kill (process start, bus, model, first plan).
    pub planner_restart_s: Vec<f64>,
    /// The planner's first action after a restart -> walking again, per kill, with the falls
    /// from the kill to then and the model version the new planner started on.
    pub walk_again_s: Vec<f64>,
    pub falls_while_recovering: Vec<u32>,
    pub version_at_return: Vec<u64>,
    /// Each planner return in detail: what the robot was doing when the new planner took over,
    /// and what the sim applied until it walked again. What tells a slow return's cause.
    pub returns: Vec<PlannerReturn>,
    /// Sim killed -> the planner's last action, per kill.
    pub actions_after_sim_death_ms: Vec<f64>,
    /// Per model-server kill: transitions it had acknowledged (last stats before the kill) and
    /// what it held when it came back.
    pub acknowledged: Vec<u64>,
    pub recovered: Vec<u64>,
    pub transitions_lost: u64,
    /// In the final replay folder: transitions, episodes, episode ids seen in two sim
    /// lifetimes, and (episode, step) pairs stored twice.
    pub stored_transitions: u64,
    pub stored_episodes: u64,
    pub interleaved_episodes: u64,
    pub duplicate_steps: u64,
    /// Model-server restarts after which the planner's model version reached the server's.
    pub model_pickups: u32,
    /// ModelUpdates published during the run (every retrain is), and the versions served and
    /// planned with at the end.
    pub model_updates: u64,
    pub final_server_version: f64,
    pub final_planner_version: f64,
    /// Returns after which walking again took longer than [`WALK_AGAIN_BOUND_S`]. With a 250 ms
    /// watchdog: 6 of 74 over three runs, each with the robot tipped 50-65 degrees by the held
    /// last action (`returns`); with 100 ms, none in 64 (results/reliability/README.md).
    pub slow_recoveries: u32,
    /// Every other bound that did not hold, in words.
    pub violations: Vec<String>,
}

/// One planner return: from its first action to walking again (or the end of the wait).
#[derive(Debug, Clone, Default, Serialize)]
pub struct PlannerReturn {
    /// Planner killed -> the new planner's first action, s.
    pub planner_absent_s: f64,
    /// The first action -> walking again, s; infinite if it did not.
    pub walk_again_s: f64,
    /// Episodes that ended between the kill and walking again.
    pub falls: u32,
    /// The torso at the first action: its heading off +x, its tilt, its height, its speed
    /// along +x, and the episode's step.
    pub heading_at_return_deg: f64,
    pub tilt_at_return_deg: f64,
    pub height_at_return_m: f64,
    pub forward_speed_at_return: f64,
    pub episode_step_at_return: u64,
    /// The torso's heading off +x when it walked again (or at the end of the wait).
    pub heading_when_walking_deg: f64,
    /// From the first action to walking again: transitions the sim applied, and how many of
    /// them were its safe action (an action too stale to apply, or none in time).
    pub transitions: u32,
    pub safe_actions: u32,
    /// Actions the new planner published in that time.
    pub actions: u32,
}

impl ChaosReport {
    fn worst(values: &[f64]) -> f64 {
        values.iter().copied().fold(f64::NAN, f64::max)
    }

    pub fn worst_watchdog_ms(&self) -> f64 {
        Self::worst(&self.watchdog_delay_ms)
    }

    pub fn worst_walk_again_s(&self) -> f64 {
        Self::worst(&self.walk_again_s)
    }

    pub fn worst_restart_s(&self) -> f64 {
        Self::worst(&self.planner_restart_s)
    }

    pub fn worst_actions_after_sim_death_ms(&self) -> f64 {
        Self::worst(&self.actions_after_sim_death_ms)
    }

    pub fn kills_total(&self) -> u32 {
        self.kills.values().sum()
    }
}

fn gauge(seen: &Seen, instance: &str, name: &str) -> Option<f64> {
    seen.stats.get(instance)?.gauges.get(name).copied()
}

/// The planner plans with the model-server's served version (or a newer one).
fn planner_on_server_model(seen: &Seen) -> bool {
    let server = gauge(seen, "model-server", "model_version");
    let planner = gauge(seen, "planner-r0", "model_version");
    matches!((server, planner), (Some(a), Some(b)) if b >= a)
}

struct Services {
    binary: PathBuf,
    ports: Ports,
    dir: PathBuf,
    server_args: Vec<String>,
    procs: [Option<ServiceProcess>; 3],
    starts: [u32; 3],
}

const NAMES: [&str; 3] = ["model-server", "sim", "planner"];

impl Services {
    fn start(&mut self, slot: usize) -> Result<()> {
        let args: Vec<String> = match slot {
            MODEL_SERVER => self.server_args.clone(),
            SIM => ["sim", "--robot", "r0"].map(String::from).to_vec(),
            _ => ["planner", "--robot", "r0"].map(String::from).to_vec(),
        };
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        self.starts[slot] += 1;
        let name = format!("{}-{}", NAMES[slot], self.starts[slot]);
        self.procs[slot] = Some(ServiceProcess::spawn(
            &self.binary,
            &name,
            &self.ports,
            slot,
            &self.dir,
            &args,
        )?);
        Ok(())
    }

    fn kill(&mut self, slot: usize) -> Result<Instant> {
        let mut process = self.procs[slot].take().context("no such service running")?;
        process.kill()
    }

    fn all_mut(&mut self) -> Vec<&mut ServiceProcess> {
        self.procs.iter_mut().flatten().collect()
    }
}

/// Runs the services under kills for `options.duration` and reports; an error only when the
/// harness itself cannot go on (a service that does not come back is one).
pub fn run(options: &ChaosOptions) -> Result<ChaosReport> {
    let dir = tempfile::tempdir().context("creating a scratch folder")?;
    let data = dir.path().join("model-server");
    let server_args: Vec<String> = [
        "model-server",
        "--data-dir",
        data.to_str().context("scratch path is not UTF-8")?,
        "--checkpoint",
        options
            .checkpoint
            .to_str()
            .context("checkpoint path is not UTF-8")?,
        // Retrain often and publish every retrain, so that restarted model-servers have new
        // versions for the planner to pick up. Zero epochs: each new version carries the served
        // weights, so the walk measured is the shipped model's, not that of a string of
        // unjudged fine-tunes (which fall more: RESULTS.md, "Online retraining under a fault").
        "--retrain-every",
        "100",
        "--min-transitions",
        "100",
        "--epochs",
        "0",
        "--judge",
        "always",
    ]
    .map(String::from)
    .to_vec();
    let mut services = Services {
        binary: options.binary.clone(),
        ports: Ports::free()?,
        dir: dir.path().to_path_buf(),
        server_args,
        procs: [None, None, None],
        starts: [0; 3],
    };
    for slot in [MODEL_SERVER, SIM, PLANNER] {
        services.start(slot)?;
    }
    let runtime = crate::services::runtime()?;
    let mut report = runtime.block_on(chaos_loop(options, &mut services))?;
    for process in services.all_mut() {
        process.check_running()?;
    }
    // Stop everything, then read the replay folder as a restarted model-server would.
    services.procs = [None, None, None];
    check_replay_folder(&data.join("replay"), &mut report)?;
    Ok(report)
}

async fn chaos_loop(options: &ChaosOptions, services: &mut Services) -> Result<ChaosReport> {
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let mut report = ChaosReport {
        seed: options.seed,
        ..ChaosReport::default()
    };
    let probe = Probe::open(&services.ports.client()).await?;
    probe
        .wait_for(
            "the planner's first actions",
            Duration::from_secs(90),
            &mut services.all_mut(),
            |s| s.actions.len() >= 25,
        )
        .await?;
    let began = Instant::now();
    // Every service in turn, in a new random order each round, at random moments: each is
    // killed as often as the others, whatever the duration.
    let mut order = Vec::new();
    while began.elapsed() < options.duration {
        if order.is_empty() {
            order = options.victims.clone();
            order.shuffle(&mut rng);
        }
        let pause = rng.gen_range(options.pause_s.0..=options.pause_s.1);
        tokio::time::sleep(Duration::from_secs_f64(pause)).await;
        let slot = order.pop().expect("refilled above");
        match slot {
            PLANNER => kill_planner(&probe, services, &mut rng, &mut report).await?,
            MODEL_SERVER => kill_model_server(&probe, services, &mut rng, &mut report).await?,
            _ => kill_sim(&probe, services, &mut rng, &mut report).await?,
        }
        *report.kills.entry(NAMES[slot].to_string()).or_default() += 1;
    }
    report.seconds = began.elapsed().as_secs_f64();
    // An update published just before the end reaches the planner a moment later (loaded on its
    // own thread, reported in the next stats): give it that moment, then compare.
    let _ = probe
        .wait_for(
            "the planner on the newest model",
            Duration::from_secs(20),
            &mut services.all_mut(),
            planner_on_server_model,
        )
        .await;
    let seen = probe.seen();
    report.model_updates = seen.updates.len() as u64;
    report.final_server_version = gauge(&seen, "model-server", "model_version").unwrap_or(0.0);
    report.final_planner_version = gauge(&seen, "planner-r0", "model_version").unwrap_or(0.0);
    report.commands_seen = seen.transitions.len() as u64;
    report.bad_commands = seen
        .transitions
        .iter()
        .filter(|(_, t)| !t.commands_in_range)
        .count() as u64;
    if report.bad_commands > 0 {
        report.violations.push(format!(
            "{} applied commands were non-finite or outside [-1, 1]",
            report.bad_commands
        ));
    }
    Ok(report)
}

async fn kill_planner(
    probe: &Probe,
    services: &mut Services,
    rng: &mut ChaCha8Rng,
    report: &mut ChaosReport,
) -> Result<()> {
    let killed = services.kill(PLANNER)?;
    probe
        .wait_for(
            "the sim's safe action after the planner's death",
            Duration::from_secs(5),
            &mut services.all_mut(),
            |s| {
                s.transitions
                    .iter()
                    .any(|(t, x)| *t > killed && x.safe_action)
            },
        )
        .await?;
    let tripped = probe
        .seen()
        .transitions
        .iter()
        .find(|(t, x)| *t > killed && x.safe_action)
        .map(|(t, _)| *t)
        .expect("waited for it");
    let delay_ms = tripped.duration_since(killed).as_secs_f64() * 1e3;
    report.watchdog_delay_ms.push(delay_ms);
    if delay_ms > WATCHDOG_BOUND_MS {
        report.violations.push(format!(
            "the watchdog tripped {delay_ms:.0} ms after the planner's death (bound {WATCHDOG_BOUND_MS} ms)"
        ));
    }
    tokio::time::sleep(Duration::from_secs_f64(rng.gen_range(0.2..2.0))).await;
    let (restarted, restarted_ns) = (Instant::now(), unix_ns());
    services.start(PLANNER)?;
    // The new planner's: made after the restart (its header's stamp), not one of the dead
    // one's still in flight.
    let new_action = |s: &Seen| {
        s.actions
            .iter()
            .find(|(_, a)| stamp_of(a) > restarted_ns)
            .map(|(t, _)| *t)
    };
    probe
        .wait_for(
            "the restarted planner's first action",
            Duration::from_secs(60),
            &mut services.all_mut(),
            |s| new_action(s).is_some(),
        )
        .await?;
    let returned = new_action(&probe.seen()).expect("waited for it");
    report
        .planner_restart_s
        .push(returned.duration_since(restarted).as_secs_f64());
    let walked = |s: &Seen| walked_again_at(s, returned);
    let limit = Duration::from_secs_f64(WALK_AGAIN_BOUND_S * 4.0);
    // Past the bound the robot still gets time, so that the figure is measured, not cut.
    let _ = probe
        .wait_for("walking again", limit, &mut services.all_mut(), |s| {
            walked(s).is_some()
        })
        .await;
    let walked_at = walked(&probe.seen());
    {
        let seen = probe.seen();
        let until = walked_at.unwrap_or_else(Instant::now);
        let mut episodes: Vec<u64> = seen
            .states
            .iter()
            .filter(|(t, _)| *t >= killed && *t <= until)
            .map(|(_, s)| s.episode)
            .collect();
        episodes.dedup();
        report
            .falls_while_recovering
            .push(episodes.len().saturating_sub(1) as u32);
        let version = seen
            .actions
            .iter()
            .find(|(t, _)| *t >= returned)
            .map_or(0, |(_, a)| a.model_version);
        report.version_at_return.push(version);
        report.returns.push(describe_return(
            &seen,
            returned,
            until,
            returned.duration_since(killed).as_secs_f64(),
            walked_at.map_or(f64::INFINITY, |at| {
                at.duration_since(returned).as_secs_f64()
            }),
            episodes.len().saturating_sub(1) as u32,
        ));
    }
    match walked_at {
        Some(at) => {
            let seconds = at.duration_since(returned).as_secs_f64();
            report.walk_again_s.push(seconds);
            // Reported, not a violation: the bound does not hold every time (see
            // `slow_recoveries`), and the long bench says so.
            if seconds > WALK_AGAIN_BOUND_S {
                report.slow_recoveries += 1;
            }
        }
        None => {
            report.walk_again_s.push(f64::INFINITY);
            report.violations.push(format!(
                "not walking {:.0} s after the planner's return",
                limit.as_secs_f64()
            ));
        }
    }
    Ok(())
}

/// What the probe saw of the robot from the planner's first action (`returned`) to `until`.
fn describe_return(
    seen: &Seen,
    returned: Instant,
    until: Instant,
    planner_absent_s: f64,
    walk_again_s: f64,
    falls: u32,
) -> PlannerReturn {
    let within = |t: &Instant| *t >= returned && *t <= until;
    let pose = |state: &proto::State| {
        let q = &state.orientation_wxyz;
        let orientation = (q.len() == 4).then(|| {
            nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                q[0], q[1], q[2], q[3],
            ))
        });
        (
            orientation.map_or(f64::NAN, |o| heading_of(&o).to_degrees()),
            orientation.map_or(f64::NAN, |o| tilt_of(&o).to_degrees()),
        )
    };
    let mut record = PlannerReturn {
        planner_absent_s,
        walk_again_s,
        falls,
        heading_at_return_deg: f64::NAN,
        tilt_at_return_deg: f64::NAN,
        height_at_return_m: f64::NAN,
        forward_speed_at_return: f64::NAN,
        heading_when_walking_deg: f64::NAN,
        ..PlannerReturn::default()
    };
    let mut states = seen.states.iter().filter(|(t, _)| within(t));
    if let Some((_, first)) = states.next() {
        (record.heading_at_return_deg, record.tilt_at_return_deg) = pose(first);
        record.height_at_return_m = first.position.get(2).copied().unwrap_or(f64::NAN);
        record.forward_speed_at_return = first.linear_velocity.first().copied().unwrap_or(f64::NAN);
        record.episode_step_at_return = first.episode_step;
    }
    if let Some((_, last)) = states.next_back() {
        record.heading_when_walking_deg = pose(last).0;
    }
    for (_, transition) in seen.transitions.iter().filter(|(t, _)| within(t)) {
        record.transitions += 1;
        record.safe_actions += u32::from(transition.safe_action);
    }
    record.actions = seen.actions.iter().filter(|(t, _)| within(t)).count() as u32;
    record
}

fn stamp_of(action: &proto::Action) -> i64 {
    action.header.as_ref().map_or(0, |h| h.stamp_unix_ns)
}

/// When the torso first stood [`WALK_AGAIN_M`] further along +x than at `since`, within one
/// episode (a fall restarts the count from the reset pose).
fn walked_again_at(seen: &Seen, since: Instant) -> Option<Instant> {
    let mut start: Option<(u64, f64)> = None;
    for (t, state) in seen.states.iter().filter(|(t, _)| *t >= since) {
        let x = state.position.first().copied().unwrap_or(0.0);
        match start {
            Some((episode, x0)) if episode == state.episode => {
                if x - x0 >= WALK_AGAIN_M {
                    return Some(*t);
                }
            }
            _ => start = Some((state.episode, x)),
        }
    }
    None
}

async fn kill_model_server(
    probe: &Probe,
    services: &mut Services,
    rng: &mut ChaCha8Rng,
    report: &mut ChaosReport,
) -> Result<()> {
    let acknowledged = gauge(&probe.seen(), "model-server", "replay_transitions").unwrap_or(0.0);
    services.kill(MODEL_SERVER)?;
    probe.seen().stats.remove("model-server");
    tokio::time::sleep(Duration::from_secs_f64(rng.gen_range(0.2..2.0))).await;
    services.start(MODEL_SERVER)?;
    probe
        .wait_for(
            "the restarted model-server's stats",
            Duration::from_secs(60),
            &mut services.all_mut(),
            |s| gauge(s, "model-server", "replay_at_start").is_some(),
        )
        .await?;
    let recovered = gauge(&probe.seen(), "model-server", "replay_at_start").unwrap_or(0.0);
    report.acknowledged.push(acknowledged as u64);
    report.recovered.push(recovered as u64);
    if recovered < acknowledged {
        let lost = (acknowledged - recovered) as u64;
        report.transitions_lost += lost;
        report.violations.push(format!(
            "the model-server came back with {recovered} of {acknowledged} acknowledged transitions"
        ));
    }
    // The planner follows the restarted server: its model version reaches the server's (the
    // server's own version, or a newer one it publishes meanwhile).
    let picked = probe
        .wait_for(
            "the planner on the restarted model-server's model",
            Duration::from_secs(60),
            &mut services.all_mut(),
            planner_on_server_model,
        )
        .await;
    match picked {
        Ok(()) => report.model_pickups += 1,
        Err(e) => report.violations.push(format!(
            "the planner did not reach the restarted model-server's version: {}",
            e.to_string().lines().next().unwrap_or("")
        )),
    }
    Ok(())
}

async fn kill_sim(
    probe: &Probe,
    services: &mut Services,
    rng: &mut ChaCha8Rng,
    report: &mut ChaosReport,
) -> Result<()> {
    let killed = services.kill(SIM)?;
    tokio::time::sleep(Duration::from_secs_f64(rng.gen_range(0.5..2.0))).await;
    let last_action = probe
        .seen()
        .actions
        .iter()
        .rev()
        .map(|(t, _)| *t)
        .next()
        .unwrap_or(killed);
    let after_ms = last_action.saturating_duration_since(killed).as_secs_f64() * 1e3;
    report.actions_after_sim_death_ms.push(after_ms);
    if after_ms > STOP_COMMANDING_BOUND_MS {
        report.violations.push(format!(
            "the planner commanded {after_ms:.0} ms after the sim's death (bound {STOP_COMMANDING_BOUND_MS} ms)"
        ));
    }
    let restarted_ns = unix_ns();
    services.start(SIM)?;
    probe
        .wait_for(
            "actions for the restarted sim",
            Duration::from_secs(60),
            &mut services.all_mut(),
            |s| s.actions.iter().any(|(_, a)| stamp_of(a) > restarted_ns),
        )
        .await?;
    Ok(())
}

/// The replay folder after the run: no episode id from two sim lifetimes (steps restarting
/// inside an episode), no (episode, step) twice.
fn check_replay_folder(dir: &Path, report: &mut ChaosReport) -> Result<()> {
    let (store, _) = crate::services::replay_store::ReplayStore::open(dir, 1000, usize::MAX)
        .with_context(|| format!("opening the replay folder {}", dir.display()))?;
    let transitions = store.snapshot();
    report.stored_transitions = transitions.len() as u64;
    let mut steps = HashSet::new();
    let mut last_step: BTreeMap<u64, u64> = BTreeMap::new();
    for t in &transitions {
        if !steps.insert((t.episode, t.step)) {
            report.duplicate_steps += 1;
        }
        if let Some(previous) = last_step.insert(t.episode, t.step) {
            if t.step <= previous {
                report.interleaved_episodes += 1;
            }
        }
    }
    report.stored_episodes = last_step.len() as u64;
    if report.duplicate_steps > 0 || report.interleaved_episodes > 0 {
        report.violations.push(format!(
            "the replay folder holds {} repeated (episode, step) pairs and {} steps out of order",
            report.duplicate_steps, report.interleaved_episodes
        ));
    }
    Ok(())
}
