//! `hobble monitor`: a live terminal view of every robot and service on the bus.

use std::collections::{BTreeMap, VecDeque};
use std::fmt::Write as _;
use std::io::Write;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, Result};

use super::walk::StateWalk;
use crate::bus::codec::{damage_of, estimated_damage_of, observation_of};
use crate::bus::{decode, keys, proto, BusConfig};
use crate::sim::{Damage, Observation};

/// Robots the monitor keeps a view of; messages about others are counted as rejected.
const MAX_ROBOTS: usize = 64;

/// Window over which the action rate is measured.
const RATE_WINDOW: Duration = Duration::from_secs(2);

fn lock(state: &Mutex<MonitorState>) -> std::sync::MutexGuard<'_, MonitorState> {
    state.lock().unwrap_or_else(|p| p.into_inner())
}

#[derive(Debug, Default)]
struct RobotView {
    state: Option<(Observation, u64, Instant)>,
    /// The last DamageEvent's damage (it names the modes; the states carry only the vector).
    damage: Damage,
    /// Motor names by index, as DamageEvents have named the broken ones.
    motor_names: std::collections::BTreeMap<usize, String>,
    /// Falls and the current episode's distance along +x, from the states.
    walk: StateWalk,
    actions: VecDeque<Instant>,
    model_version: Option<u64>,
    /// The planner's estimate (damage_source = "estimated"): spec, margin, seconds since it
    /// changed.
    estimate: Option<(String, f64, f64)>,
}

#[derive(Debug, Default)]
struct ServiceView {
    alive: bool,
    stats: Option<proto::ServiceStats>,
}

/// Everything the monitor has seen; rendering is a pure function of it.
#[derive(Debug, Default)]
pub struct MonitorState {
    robots: BTreeMap<String, RobotView>,
    services: BTreeMap<String, ServiceView>,
    rejected: u64,
}

impl MonitorState {
    /// The view of the robot a valid message on `key` is about. Call it only once the message
    /// decoded: garbage must not create robots. At most `MAX_ROBOTS` are shown.
    fn robot(&mut self, key: &str) -> Option<&mut RobotView> {
        let robot = keys::robot_of(key)?;
        if !self.robots.contains_key(robot) && self.robots.len() >= MAX_ROBOTS {
            return None;
        }
        Some(self.robots.entry(robot.to_string()).or_default())
    }

    fn on_state(&mut self, key: &str, bytes: &[u8]) {
        let parsed = decode::<proto::State>(bytes).and_then(|m| Ok((observation_of(&m)?, m)));
        match parsed
            .ok()
            .and_then(|parsed| Some((parsed, self.robot(key)?)))
        {
            Some(((observation, message), view)) => {
                view.walk.observe(&message);
                view.state = Some((observation, message.episode, Instant::now()));
            }
            None => self.rejected += 1,
        }
    }

    fn on_damage(&mut self, key: &str, bytes: &[u8]) {
        match decode::<proto::DamageEvent>(bytes)
            .and_then(|m| Ok((damage_of(&m)?, m)))
            .ok()
            .and_then(|parsed| Some((parsed, self.robot(key)?)))
        {
            Some(((damage, message), view)) => {
                view.damage = damage;
                for status in message.faults {
                    view.motor_names.insert(status.motor as usize, status.name);
                }
            }
            None => self.rejected += 1,
        }
    }

    fn on_estimate(&mut self, key: &str, bytes: &[u8]) {
        let parsed = decode::<proto::DamageEstimate>(bytes)
            .and_then(|m| estimated_damage_of(&m).map(|vector| (vector, m)));
        match parsed
            .ok()
            .and_then(|parsed| Some((parsed, self.robot(key)?)))
        {
            Some(((vector, message), view)) => {
                view.estimate = Some((
                    Damage::from_health_vector(&vector).to_string(),
                    message.margin_nats,
                    message.since_change_s,
                ));
            }
            None => self.rejected += 1,
        }
    }

    fn on_action(&mut self, key: &str, bytes: &[u8]) {
        match decode::<proto::Action>(bytes)
            .ok()
            .and_then(|action| Some((action, self.robot(key)?)))
        {
            Some((action, view)) => {
                let now = Instant::now();
                view.actions.push_back(now);
                while view
                    .actions
                    .front()
                    .is_some_and(|t| now.duration_since(*t) > RATE_WINDOW)
                {
                    view.actions.pop_front();
                }
                view.model_version = Some(action.model_version);
            }
            None => self.rejected += 1,
        }
    }

    fn on_stats(&mut self, key: &str, bytes: &[u8]) {
        match (decode::<proto::ServiceStats>(bytes), keys::robot_of(key)) {
            (Ok(stats), Some(instance)) => {
                self.services.entry(instance.to_string()).or_default().stats = Some(stats)
            }
            _ => self.rejected += 1,
        }
    }

    fn on_liveliness(&mut self, key: &str, alive: bool) {
        if let Some(instance) = keys::robot_of(key) {
            self.services.entry(instance.to_string()).or_default().alive = alive;
        }
    }

    fn planner_stats(&self, robot: &str) -> Option<&proto::ServiceStats> {
        self.services
            .get(&format!("planner-{robot}"))
            .and_then(|s| s.stats.as_ref())
    }

    /// Every service's counters, gauges and error counts, one block per service.
    pub fn render_stats(&self) -> String {
        let mut out = String::new();
        for (name, service) in &self.services {
            let Some(stats) = &service.stats else {
                continue;
            };
            let mut counters: Vec<_> = stats.counters.iter().collect();
            counters.sort();
            let mut gauges: Vec<_> = stats.gauges.iter().collect();
            gauges.sort_by(|a, b| a.0.cmp(b.0));
            let mut errors: Vec<_> = stats.errors.iter().collect();
            errors.sort();
            let _ = writeln!(out, "{name} (up {:.0} s)", stats.uptime_s);
            let _ = writeln!(
                out,
                "  counters: {}",
                counters
                    .iter()
                    .map(|(k, v)| format!("{k}={v}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
            let _ = writeln!(
                out,
                "  gauges:   {}",
                gauges
                    .iter()
                    .map(|(k, v)| format!("{k}={v:.2}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
            if !errors.is_empty() {
                let _ = writeln!(
                    out,
                    "  dropped:  {}",
                    errors
                        .iter()
                        .map(|(k, v)| format!("{k}={v}"))
                        .collect::<Vec<_>>()
                        .join(" ")
                );
            }
        }
        out
    }

    pub fn render(&self, now: Instant) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "hobble monitor   (robots on the bus: {})",
            self.robots.len()
        );
        let _ = writeln!(
            out,
            "{:<6} {:>8} {:>8} {:>7} {:>8} {:>8} {:>9} {:>6} {:>8} {:>8} {:>8} {:>7} {:>6}  damage (true | planner's estimate)",
            "robot", "x m", "y m", "v m/s", "heading", "ep +x m", "falls/min", "age s", "act Hz", "plan p50", "plan p99", "misses", "model"
        );
        for (robot, view) in &self.robots {
            let (x, y, v, heading, age) = match &view.state {
                Some((obs, _, at)) => {
                    let p = obs.position();
                    let vel = obs.linear_velocity();
                    (
                        format!("{:.2}", p.x),
                        format!("{:.2}", p.y),
                        format!("{:.2}", vel.x.hypot(vel.y)),
                        format!("{:.0}°", obs.heading().to_degrees()),
                        format!("{:.1}", now.duration_since(*at).as_secs_f64()),
                    )
                }
                None => ("-".into(), "-".into(), "-".into(), "-".into(), "-".into()),
            };
            let recent: Vec<&Instant> = view
                .actions
                .iter()
                .filter(|t| now.duration_since(**t) <= RATE_WINDOW)
                .collect();
            // Over the window, or over what the monitor has seen of it so far.
            let span = recent.first().map_or(RATE_WINDOW, |first| {
                now.duration_since(**first)
                    .max(Duration::from_millis(200))
                    .min(RATE_WINDOW)
            });
            let rate = recent.len() as f64 / span.as_secs_f64();
            let planner = self.planner_stats(robot);
            let gauge = |name: &str| {
                planner
                    .and_then(|s| s.gauges.get(name))
                    .map_or("-".to_string(), |v| format!("{v:.1}ms"))
            };
            let misses = planner
                .and_then(|s| s.counters.get("deadline_misses"))
                .map_or("-".to_string(), |v| v.to_string());
            let model = view
                .model_version
                .map_or("-".to_string(), |v| format!("v{v}"));
            let mut damage = view.state.as_ref().map_or_else(
                || damage_label(&view.damage, None, &view.motor_names),
                |(obs, _, _)| damage_label(&view.damage, Some(&obs.damage), &view.motor_names),
            );
            if let Some((estimate, margin, since)) = &view.estimate {
                let _ = write!(
                    damage,
                    " | est. {estimate} (margin {margin:.0} nats, held {since:.1} s)"
                );
            }
            let walk = view.walk.metrics();
            let (episode_distance, falls) = if view.state.is_some() {
                (
                    format!("{:.2}", view.walk.episode_distance()),
                    format!("{:.1}", walk.falls_per_minute),
                )
            } else {
                ("-".into(), "-".into())
            };
            let _ = writeln!(
                out,
                "{robot:<6} {x:>8} {y:>8} {v:>7} {heading:>8} {episode_distance:>8} {falls:>9} {age:>6} {rate:>8.1} {:>8} {:>8} {misses:>7} {model:>6}  {damage}",
                gauge("plan_ms_p50"),
                gauge("plan_ms_p99")
            );
        }
        let _ = writeln!(out);
        let services: Vec<String> = self
            .services
            .iter()
            .map(|(name, s)| {
                let errors: u64 = s.stats.as_ref().map_or(0, |st| st.errors.values().sum());
                format!(
                    "{name} {}{}",
                    if s.alive { "up" } else { "DOWN" },
                    if errors > 0 {
                        format!(" ({errors} bad msgs)")
                    } else {
                        String::new()
                    }
                )
            })
            .collect();
        let _ = writeln!(
            out,
            "services: {}",
            if services.is_empty() {
                "none seen yet".into()
            } else {
                services.join(" | ")
            }
        );
        if let Some(server) = self
            .services
            .get("model-server")
            .and_then(|s| s.stats.as_ref())
        {
            let g = |k: &str| server.gauges.get(k).copied().unwrap_or(0.0);
            let _ = writeln!(out, "model-server: version {} | replay {} transitions | retrains {} | last retrain {:.1}s", g("model_version"), g("replay_transitions"), server.counters.get("retrains").copied().unwrap_or(0), g("last_retrain_s"));
        }
        if self.rejected > 0 {
            let _ = writeln!(
                out,
                "monitor: {} undecodable messages ignored",
                self.rejected
            );
        }
        out
    }
}

/// What the robot's damage is. The states' vector is the truth (a monitor started after a fault
/// has seen no DamageEvent); the last DamageEvent names the modes when it agrees with it.
/// `names`: the motors' names where known.
fn damage_label(
    event: &Damage,
    vector: Option<&[f64]>,
    names: &std::collections::BTreeMap<usize, String>,
) -> String {
    let Some(vector) = vector.filter(|v| **v != event.health_vector(v.len())) else {
        return if event.is_healthy() {
            "healthy".into()
        } else {
            event.to_string()
        };
    };
    let faults: Vec<String> = vector
        .iter()
        .enumerate()
        .filter(|(_, &h)| h < 1.0)
        .map(|(motor, &h)| {
            let name = names
                .get(&motor)
                .map_or_else(String::new, |name| format!(" ({name})"));
            if h == 0.0 {
                format!("{motor}:off{name}")
            } else {
                format!("{motor}:weak={h}{name}")
            }
        })
        .collect();
    if faults.is_empty() {
        "healthy".into()
    } else {
        faults.join(",")
    }
}

/// Runs until Ctrl-C, or for `duration` (then prints the last view once more and returns).
/// `plain` prints views one after another instead of redrawing the screen; `with_stats` adds
/// every service's counters and gauges.
pub async fn run(
    bus: &BusConfig,
    refresh: Duration,
    duration: Option<Duration>,
    plain: bool,
    with_stats: bool,
) -> Result<()> {
    let session = bus.open().await?;
    let state = Arc::new(Mutex::new(MonitorState::default()));
    let mut subscribers = Vec::new();
    for (pattern, handler) in [
        (
            keys::ALL_STATES,
            MonitorState::on_state as fn(&mut MonitorState, &str, &[u8]),
        ),
        (keys::ALL_DAMAGE, MonitorState::on_damage),
        (keys::ALL_ACTIONS, MonitorState::on_action),
        (keys::ALL_DAMAGE_ESTIMATES, MonitorState::on_estimate),
        (keys::ALL_STATS, MonitorState::on_stats),
    ] {
        let state = state.clone();
        let subscriber = session
            .declare_subscriber(pattern)
            .callback(move |sample| {
                handler(
                    &mut lock(&state),
                    sample.key_expr().as_str(),
                    &sample.payload().to_bytes(),
                )
            })
            .await
            .map_err(|e| anyhow!("subscribing to {pattern}: {e}"))?;
        subscribers.push(subscriber);
    }
    let liveliness = {
        let state = state.clone();
        session
            .liveliness()
            .declare_subscriber(keys::ALL_ALIVE)
            .history(true)
            .callback(move |sample| {
                lock(&state).on_liveliness(
                    sample.key_expr().as_str(),
                    sample.kind() == zenoh::sample::SampleKind::Put,
                )
            })
            .await
            .map_err(|e| anyhow!("watching liveliness: {e}"))?
    };
    let began = Instant::now();
    let mut tick = tokio::time::interval(refresh);
    let mut stdout = std::io::stdout();
    loop {
        tokio::select! {
            _ = tick.tick() => {}
            _ = tokio::signal::ctrl_c() => break,
        }
        let view = {
            let state = lock(&state);
            let mut view = state.render(Instant::now());
            if with_stats {
                view.push('\n');
                view.push_str(&state.render_stats());
            }
            view
        };
        if plain {
            let _ = writeln!(stdout, "{view}");
        } else {
            // Clear the screen and home the cursor, then draw.
            let _ = write!(stdout, "\x1b[2J\x1b[H{view}\n(Ctrl-C to quit)\n");
        }
        let _ = stdout.flush();
        if duration.is_some_and(|d| began.elapsed() >= d) {
            break;
        }
    }
    drop(liveliness);
    drop(subscribers);
    session.close().await.map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bus::codec::{state_message, StateMeta};
    use crate::bus::Stamper;
    use crate::test_robots::QUADRUPED_MOTORS;
    use prost::Message;

    #[test]
    fn garbage_creates_no_robot_and_invented_robots_are_bounded() {
        let mut monitor = MonitorState::default();
        monitor.on_state("hobble/ghost/state", b"\xff\xfe not a state");
        monitor.on_action("hobble/ghost/action", b"\x08");
        monitor.on_damage("hobble/ghost/damage", &[0xff; 7]);
        monitor.on_estimate("hobble/ghost/damage_estimate", &[0x12; 3]);
        assert!(
            monitor.robots.is_empty(),
            "garbage made robots: {:?}",
            monitor.robots.keys()
        );
        assert_eq!(monitor.rejected, 4);

        let mut observation = Observation {
            state: vec![0.0; 26],
            damage: vec![1.0; QUADRUPED_MOTORS],
            angular_velocity: None,
        };
        observation.state[2] = 0.3;
        observation.state[3] = 1.0;
        let mut stamper = Stamper::new("test");
        for robot in 0..(MAX_ROBOTS + 10) {
            let message = state_message(
                stamper.header(),
                &format!("r{robot}"),
                &observation,
                StateMeta {
                    sim_time_s: 0.0,
                    episode: 0,
                    episode_step: 0,
                    fallen: false,
                },
            );
            monitor.on_state(&format!("hobble/r{robot}/state"), &message.encode_to_vec());
        }
        assert_eq!(monitor.robots.len(), MAX_ROBOTS);
        assert_eq!(monitor.rejected, 4 + 10);
        assert!(monitor.render(Instant::now()).contains("r0 "));
    }

    #[test]
    fn the_planners_estimate_is_shown_beside_the_true_damage() {
        let mut monitor = MonitorState::default();
        let mut observation = Observation {
            state: vec![0.0; 26],
            damage: vec![1.0; QUADRUPED_MOTORS],
            angular_velocity: None,
        };
        observation.state[2] = 0.3;
        observation.state[3] = 1.0;
        observation.damage[6] = 0.0;
        let meta = StateMeta {
            sim_time_s: 0.0,
            episode: 0,
            episode_step: 0,
            fallen: false,
        };
        let mut stamper = Stamper::new("test");
        let state = state_message(stamper.header(), "r0", &observation, meta);
        monitor.on_state("hobble/r0/state", &state.encode_to_vec());
        let mut damage = [1.0; QUADRUPED_MOTORS];
        damage[4] = 0.0;
        let estimate = proto::DamageEstimate {
            header: Some(stamper.header()),
            robot_id: "r0".into(),
            damage: damage.to_vec(),
            spec: "4:dead".into(),
            motor_damage: vec![0.0; QUADRUPED_MOTORS],
            margin_nats: 12.4,
            since_change_s: 3.2,
            ..Default::default()
        };
        monitor.on_estimate("hobble/r0/damage_estimate", &estimate.encode_to_vec());
        let view = monitor.render(Instant::now());
        // The truth (from the states: motor 6 off; no DamageEvent has named it) and the
        // planner's wrong estimate, side by side.
        assert!(
            view.contains("6:off | est. 4:dead (margin 12 nats, held 3.2 s)"),
            "{view}"
        );
        // An estimate with a value outside [0, 1] is refused.
        let bad = proto::DamageEstimate {
            damage: vec![2.0; QUADRUPED_MOTORS],
            ..estimate
        };
        monitor.on_estimate("hobble/r0/damage_estimate", &bad.encode_to_vec());
        assert_eq!(monitor.rejected, 1);
    }
}
