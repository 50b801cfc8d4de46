//! Starting services as child processes on free loopback ports, and a [`Probe`] that watches the
//! bus: what the integration tests and `hobble bench services` do (deploy/up starts the same
//! processes in shell, on fixed ports).

use std::collections::BTreeMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Context, Result};

use crate::bus::session::free_loopback_ports;
use crate::bus::{decode, keys, proto, BusConfig};

/// One slot per service: model-server, sim, planner.
pub const SLOTS: usize = 3;
pub const MODEL_SERVER: usize = 0;
pub const SIM: usize = 1;
pub const PLANNER: usize = 2;

/// Free loopback ports, one per slot, found by binding port 0.
#[derive(Debug, Clone)]
pub struct Ports(pub [u16; SLOTS]);

impl Ports {
    pub fn free() -> Result<Self> {
        let ports = free_loopback_ports(SLOTS)?;
        Ok(Ports(ports.try_into().expect("one port per slot")))
    }

    /// `n` more free loopback ports (extra processes that listen too).
    pub fn free_many(n: usize) -> Result<Vec<u16>> {
        free_loopback_ports(n)
    }

    pub fn endpoint(&self, slot: usize) -> String {
        format!("tcp/127.0.0.1:{}", self.0[slot])
    }

    pub fn all(&self) -> Vec<String> {
        (0..SLOTS).map(|i| self.endpoint(i)).collect()
    }

    /// For a tool or probe that only connects.
    pub fn client(&self) -> BusConfig {
        BusConfig {
            connect: self.all(),
            ..BusConfig::default()
        }
    }
}

/// A child process, killed when dropped; its stderr goes to a log file.
pub struct ServiceProcess {
    pub name: String,
    pub log: PathBuf,
    child: Child,
}

impl ServiceProcess {
    /// Starts `binary args... --listen <slot> --connect <every slot>`.
    pub fn spawn(
        binary: &Path,
        name: &str,
        ports: &Ports,
        slot: usize,
        log_dir: &Path,
        args: &[&str],
    ) -> Result<Self> {
        Self::start(binary, name, ports, Some(slot), log_dir, args, &[])
    }

    fn start(
        binary: &Path,
        name: &str,
        ports: &Ports,
        slot: Option<usize>,
        log_dir: &Path,
        args: &[&str],
        env: &[(&str, &str)],
    ) -> Result<Self> {
        let log = log_dir.join(format!("{name}.log"));
        let out = File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let mut command = Command::new(binary);
        command.args(args);
        if let Some(slot) = slot {
            command.arg("--listen").arg(ports.endpoint(slot));
        }
        for endpoint in ports.all() {
            command.arg("--connect").arg(endpoint);
        }
        command
            .env("RUST_BACKTRACE", "0")
            .env("RUST_LOG", "info,zenoh=warn")
            .envs(env.iter().copied())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(out);
        let child = command
            .spawn()
            .with_context(|| format!("starting {name} ({})", binary.display()))?;
        Ok(Self {
            name: name.into(),
            log,
            child,
        })
    }

    /// Starts `binary args... --connect <every slot>` with no `--listen` slot: for processes
    /// beyond the three slots (a load test's extra sims pass their own `--listen` in `args`).
    pub fn spawn_connecting(
        binary: &Path,
        name: &str,
        ports: &Ports,
        log_dir: &Path,
        args: &[&str],
    ) -> Result<Self> {
        Self::start(binary, name, ports, None, log_dir, args, &[])
    }

    /// As [`Self::spawn_connecting`], with environment variables set (e.g. a viewer's DISPLAY).
    pub fn spawn_connecting_with_env(
        binary: &Path,
        name: &str,
        ports: &Ports,
        log_dir: &Path,
        args: &[&str],
        env: &[(&str, &str)],
    ) -> Result<Self> {
        Self::start(binary, name, ports, None, log_dir, args, env)
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// An error with the log's tail if the process has exited.
    pub fn check_running(&mut self) -> Result<()> {
        if let Some(status) = self.child.try_wait()? {
            let log = std::fs::read_to_string(&self.log).unwrap_or_default();
            let tail: Vec<&str> = log
                .lines()
                .rev()
                .take(30)
                .collect::<Vec<_>>()
                .into_iter()
                .rev()
                .collect();
            bail!(
                "{} exited ({status}); log tail:\n{}",
                self.name,
                tail.join("\n")
            );
        }
        Ok(())
    }

    /// SIGKILL, as a crash would: no shutdown code runs. Returns when the process is gone.
    pub fn kill(&mut self) -> Result<Instant> {
        let at = Instant::now();
        self.child
            .kill()
            .with_context(|| format!("killing {}", self.name))?;
        self.child.wait()?;
        Ok(at)
    }

    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// Waits for a process that ends by itself (a recorder with `--for-s`); an error if it is
    /// still running after `timeout` or exits unsuccessfully.
    pub fn wait_for_exit(&mut self, timeout: Duration) -> Result<()> {
        let began = Instant::now();
        while began.elapsed() < timeout {
            if let Some(status) = self.child.try_wait()? {
                if status.success() {
                    return Ok(());
                }
                bail!(
                    "{} exited ({status}); log:
{}",
                    self.name,
                    self.log_text()
                );
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        bail!("{} still running after {timeout:?}", self.name)
    }
}

impl Drop for ServiceProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// What a [`Probe`] saw, with arrival times.
#[derive(Debug, Default)]
pub struct Seen {
    pub states: Vec<(Instant, proto::State)>,
    pub actions: Vec<(Instant, proto::Action)>,
    pub damage: Vec<proto::DamageEvent>,
    /// Newest ServiceStats per instance.
    pub stats: BTreeMap<String, proto::ServiceStats>,
    /// (arrival, version, validation) of every ModelUpdate (checkpoints are not kept).
    pub updates: Vec<(Instant, u64, Option<proto::ValidationMetrics>)>,
    /// Every DamageEstimate of a planner with `damage_source = "estimated"`.
    pub estimates: Vec<(Instant, proto::DamageEstimate)>,
    /// Every Transition, summarised (the full messages would hold two States each).
    pub transitions: Vec<(Instant, TransitionSeen)>,
}

/// What a probe keeps of a Transition.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TransitionSeen {
    /// The sim applied its safe action (the watchdog had tripped).
    pub safe_action: bool,
    /// Every applied command finite and within [-1, 1].
    pub commands_in_range: bool,
    pub episode: u64,
    pub episode_step: u64,
}

impl TransitionSeen {
    fn of(message: &proto::Transition) -> Self {
        let state = message.state.as_ref();
        Self {
            safe_action: message.safe_action,
            commands_in_range: message
                .action
                .iter()
                .all(|a| a.is_finite() && a.abs() <= 1.0),
            episode: state.map_or(0, |s| s.episode),
            episode_step: state.map_or(0, |s| s.episode_step),
        }
    }
}

impl Seen {
    /// Counter `name` in the newest ServiceStats of `instance` (e.g. "planner-r0"); 0 before
    /// any stats, or when the counter has not moved yet.
    pub fn counter(&self, instance: &str, name: &str) -> u64 {
        self.stats
            .get(instance)
            .and_then(|s| s.counters.get(name).copied())
            .unwrap_or(0)
    }

    /// Gauge `name` in the newest ServiceStats of `instance`; None before it is first set.
    pub fn gauge(&self, instance: &str, name: &str) -> Option<f64> {
        self.stats
            .get(instance)
            .and_then(|s| s.gauges.get(name).copied())
    }

    pub fn states_since(&self, since: Instant) -> impl Iterator<Item = &proto::State> {
        self.states
            .iter()
            .filter(move |(t, _)| *t >= since)
            .map(|(_, s)| s)
    }

    pub fn actions_since(&self, since: Instant) -> impl Iterator<Item = &proto::Action> {
        self.actions
            .iter()
            .filter(move |(t, _)| *t >= since)
            .map(|(_, a)| a)
    }

    /// The walk since `since`, measured per episode along +x (falls, distance before the first
    /// fall, drift), as `hobble evaluate` measures it.
    pub fn walk_since(&self, since: Instant) -> crate::evaluate::WalkMetrics {
        crate::services::walk::walk_of(self.states_since(since), 0.0)
    }
}

/// A bus session that records states, actions, transitions, damage events and estimates, stats
/// and model updates.
pub struct Probe {
    pub session: zenoh::Session,
    seen: Arc<Mutex<Seen>>,
    _subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
}

impl Probe {
    pub async fn open(bus: &BusConfig) -> Result<Self> {
        let session = bus.open().await?;
        let seen = Arc::new(Mutex::new(Seen::default()));
        type Handler = fn(&mut Seen, &str, &[u8]);
        let handlers: [(&str, Handler); 7] = [
            (keys::ALL_TRANSITIONS, |s, _, b| {
                s.transitions.extend(
                    decode::<proto::Transition>(b)
                        .ok()
                        .map(|m| (Instant::now(), TransitionSeen::of(&m))),
                )
            }),
            (keys::ALL_STATES, |s, _, b| {
                s.states.extend(decode(b).ok().map(|m| (Instant::now(), m)))
            }),
            (keys::ALL_ACTIONS, |s, _, b| {
                s.actions
                    .extend(decode(b).ok().map(|m| (Instant::now(), m)))
            }),
            (keys::ALL_DAMAGE, |s, _, b| s.damage.extend(decode(b).ok())),
            (keys::ALL_DAMAGE_ESTIMATES, |s, _, b| {
                s.estimates
                    .extend(decode(b).ok().map(|m| (Instant::now(), m)))
            }),
            (keys::ALL_STATS, |s, k, b| {
                if let (Ok(m), Some(instance)) =
                    (decode::<proto::ServiceStats>(b), keys::robot_of(k))
                {
                    s.stats.insert(instance.to_string(), m);
                }
            }),
            (keys::MODEL_UPDATE, |s, _, b| {
                if let Ok(m) = decode::<proto::ModelUpdate>(b) {
                    s.updates.push((Instant::now(), m.version, m.validation));
                }
            }),
        ];
        let mut subscribers = Vec::new();
        for (pattern, handler) in handlers {
            let seen = seen.clone();
            let subscriber = session
                .declare_subscriber(pattern)
                .callback(move |sample| {
                    handler(
                        &mut seen.lock().unwrap_or_else(|p| p.into_inner()),
                        sample.key_expr().as_str(),
                        &sample.payload().to_bytes(),
                    )
                })
                .await
                .map_err(|e| anyhow!("probe subscribing to {pattern}: {e}"))?;
            subscribers.push(subscriber);
        }
        Ok(Self {
            session,
            seen,
            _subscribers: subscribers,
        })
    }

    pub fn seen(&self) -> MutexGuard<'_, Seen> {
        self.seen.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Polls until `check` holds; an error names `what` and carries the services' logs if it
    /// does not within `timeout` or a service exits.
    pub async fn wait_for(
        &self,
        what: &str,
        timeout: Duration,
        services: &mut [&mut ServiceProcess],
        check: impl Fn(&Seen) -> bool,
    ) -> Result<()> {
        let deadline = Instant::now() + timeout;
        while !check(&self.seen()) {
            for s in services.iter_mut() {
                s.check_running()?;
            }
            if Instant::now() > deadline {
                let logs: Vec<String> = services
                    .iter()
                    .map(|s| format!("--- {}:\n{}", s.name, s.log_text()))
                    .collect();
                bail!(
                    "timed out after {timeout:?} waiting for {what}\n{}",
                    logs.join("\n")
                );
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        Ok(())
    }
}
