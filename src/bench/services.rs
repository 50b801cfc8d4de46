//! `hobble bench services`: the three services as processes on loopback, measured from a probe on
//! the bus. Phases: (1) real time: state -> action latency, control-period jitter, plan latency,
//! the sim's real-time factor; (2) lockstep: how fast sim + planner run when the sim waits for each
//! action; (3) model-update turnaround: transitions in -> a new model version out.

use std::path::Path;
use std::time::{Duration, Instant};

use anyhow::{Context, Result};
use prost::Message;
use serde::Serialize;

use crate::bus::codec::{state_message, StateMeta};
use crate::bus::{keys, proto, Percentiles, Stamper};
use crate::services::launch::{Ports, Probe, ServiceProcess, MODEL_SERVER, PLANNER, SIM};
use crate::sim::{EnvConfig, Policy, RandomPolicy, RobotEnv};

#[derive(Debug, Clone, Serialize)]
pub struct ServicesBenchReport {
    pub seconds: f64,
    pub control_period_ms: f64,
    /// Probe-side: arrival of State n to arrival of the first Action answering n.
    pub state_to_action_ms_p50: f64,
    pub state_to_action_ms_p99: f64,
    pub latency_samples: usize,
    /// Probe-side: arrival of State n to the first Action planned from n (`plan_state_sequence`
    /// = n): sensing to acting on a fresh plan.
    pub state_to_fresh_action_ms_p50: f64,
    pub state_to_fresh_action_ms_p99: f64,
    /// Probe-side: |interval between consecutive actions - control period|.
    pub action_interval_jitter_ms_p50: f64,
    pub action_interval_jitter_ms_p99: f64,
    /// The planner's own measurement of its control loop's period error.
    pub control_jitter_ms_p50: f64,
    pub control_jitter_ms_p99: f64,
    pub plan_ms_p50: f64,
    pub plan_ms_p99: f64,
    pub plans: u64,
    pub deadline_misses: u64,
    pub actions_per_s: f64,
    /// Simulated seconds per wall second with `--clock realtime` (1.0 is the target).
    pub sim_realtime_factor: f64,
    /// With `--clock lockstep` and the planner in the loop.
    pub lockstep_steps_per_s: f64,
    pub lockstep_realtime_factor: f64,
    pub turnaround_transitions: usize,
    /// Last transition published -> ModelUpdate received; `None` if no update came (the
    /// retrained model was not better on held-out data).
    pub model_update_turnaround_s: Option<f64>,
    /// The model-server's own time for that retrain (fit + the judge).
    pub retrain_s: f64,
    /// Of which the fit (fine-tune) alone.
    pub fit_s: f64,
}

/// |interval - period| between consecutive arrivals, ms.
pub(crate) fn interval_jitter_ms(arrivals: &[Instant], period_ms: f64) -> Vec<f64> {
    arrivals
        .windows(2)
        .map(|w| (w[1].duration_since(w[0]).as_secs_f64() * 1e3 - period_ms).abs())
        .collect()
}

pub(crate) fn quantile(samples: &[f64], q: f64) -> f64 {
    let mut p = Percentiles::new(samples.len().max(1));
    samples.iter().for_each(|&v| p.push(v));
    p.quantile(q).unwrap_or(f64::NAN)
}

pub(crate) fn gauge(stats: Option<&proto::ServiceStats>, name: &str) -> f64 {
    stats
        .and_then(|s| s.gauges.get(name))
        .copied()
        .unwrap_or(f64::NAN)
}

pub fn run(
    binary: &Path,
    checkpoint: &Path,
    seconds: f64,
    turnaround_transitions: usize,
) -> Result<ServicesBenchReport> {
    let dir = tempfile::tempdir().context("creating a scratch folder")?;
    let runtime = crate::services::runtime()?;
    let checkpoint = checkpoint
        .to_str()
        .context("checkpoint path is not UTF-8")?;
    let data = dir.path().join("model-server");
    let data = data.to_str().context("scratch path is not UTF-8")?;
    let window = Duration::from_secs_f64(seconds);

    // Phase 1: real time.
    let ports = Ports::free()?;
    let mut server = ServiceProcess::spawn(
        binary,
        "model-server",
        &ports,
        MODEL_SERVER,
        dir.path(),
        &[
            "model-server",
            "--data-dir",
            data,
            "--checkpoint",
            checkpoint,
            "--min-transitions",
            "100000000",
        ],
    )?;
    let mut sim = ServiceProcess::spawn(binary, "sim", &ports, SIM, dir.path(), &["sim"])?;
    let mut planner =
        ServiceProcess::spawn(binary, "planner", &ports, PLANNER, dir.path(), &["planner"])?;
    let mut report = runtime.block_on(async {
        let probe = Probe::open(&ports.client()).await?;
        probe
            .wait_for(
                "actions",
                Duration::from_secs(60),
                &mut [&mut server, &mut sim, &mut planner],
                |s| s.actions.len() >= 25,
            )
            .await?;
        let began = Instant::now();
        tokio::time::sleep(window).await;
        // Stats are published once a second: wait for ones that cover the window.
        tokio::time::sleep(Duration::from_millis(1100)).await;
        let seen = probe.seen();
        let states: Vec<&(Instant, proto::State)> =
            seen.states.iter().filter(|(t, _)| *t >= began).collect();
        let actions: Vec<&(Instant, proto::Action)> =
            seen.actions.iter().filter(|(t, _)| *t >= began).collect();
        let (mut latency, mut fresh) = (Vec::new(), Vec::new());
        for (arrived, state) in &states {
            let sequence = state.header.as_ref().map_or(0, |h| h.sequence);
            if let Some((answered, _)) = actions
                .iter()
                .find(|(t, a)| a.state_sequence == sequence && t >= arrived)
            {
                latency.push(answered.duration_since(*arrived).as_secs_f64() * 1e3);
            }
            if let Some((answered, _)) = actions
                .iter()
                .find(|(t, a)| a.plan_state_sequence == sequence && t >= arrived)
            {
                fresh.push(answered.duration_since(*arrived).as_secs_f64() * 1e3);
            }
        }
        let period_ms = 40.0;
        let arrivals: Vec<Instant> = actions.iter().map(|(t, _)| *t).collect();
        let jitter = interval_jitter_ms(&arrivals, period_ms);
        let planner_stats = seen.stats.get("planner-r0");
        let counter = |name: &str| seen.counter("planner-r0", name);
        Ok::<_, anyhow::Error>(ServicesBenchReport {
            seconds,
            control_period_ms: period_ms,
            state_to_action_ms_p50: quantile(&latency, 0.5),
            state_to_action_ms_p99: quantile(&latency, 0.99),
            latency_samples: latency.len(),
            state_to_fresh_action_ms_p50: quantile(&fresh, 0.5),
            state_to_fresh_action_ms_p99: quantile(&fresh, 0.99),
            action_interval_jitter_ms_p50: quantile(&jitter, 0.5),
            action_interval_jitter_ms_p99: quantile(&jitter, 0.99),
            control_jitter_ms_p50: gauge(planner_stats, "control_jitter_ms_p50"),
            control_jitter_ms_p99: gauge(planner_stats, "control_jitter_ms_p99"),
            plan_ms_p50: gauge(planner_stats, "plan_ms_p50"),
            plan_ms_p99: gauge(planner_stats, "plan_ms_p99"),
            plans: counter("plans"),
            deadline_misses: counter("deadline_misses"),
            actions_per_s: actions.len() as f64 / seconds,
            sim_realtime_factor: gauge(seen.stats.get("sim-r0"), "real_time_factor"),
            lockstep_steps_per_s: 0.0,
            lockstep_realtime_factor: 0.0,
            turnaround_transitions,
            model_update_turnaround_s: None,
            retrain_s: f64::NAN,
            fit_s: f64::NAN,
        })
    })?;
    drop((sim, planner));

    // Phase 2: lockstep, sim and planner only.
    let ports2 = Ports::free()?;
    let mut sim = ServiceProcess::spawn(
        binary,
        "sim-lockstep",
        &ports2,
        SIM,
        dir.path(),
        &["sim", "--clock", "lockstep"],
    )?;
    let mut planner = ServiceProcess::spawn(
        binary,
        "planner-lockstep",
        &ports2,
        PLANNER,
        dir.path(),
        &["planner", "--clock", "lockstep", "--checkpoint", checkpoint],
    )?;
    let steps_per_s = runtime.block_on(async {
        let probe = Probe::open(&ports2.client()).await?;
        probe
            .wait_for(
                "lockstep actions",
                Duration::from_secs(60),
                &mut [&mut sim, &mut planner],
                |s| s.actions.len() >= 25,
            )
            .await?;
        let began = Instant::now();
        let first = probe.seen().states.len();
        tokio::time::sleep(window).await;
        let steps = probe.seen().states.len() - first;
        Ok::<_, anyhow::Error>(steps as f64 / began.elapsed().as_secs_f64())
    })?;
    report.lockstep_steps_per_s = steps_per_s;
    report.lockstep_realtime_factor = steps_per_s * report.control_period_ms / 1e3;
    drop((sim, planner, server));

    // Phase 3: the model-server alone, fed transitions by the probe as fast as it takes them.
    let ports3 = Ports::free()?;
    let data3 = dir.path().join("model-server-turnaround");
    let every = turnaround_transitions.to_string();
    let mut server = ServiceProcess::spawn(
        binary,
        "model-server-turnaround",
        &ports3,
        MODEL_SERVER,
        dir.path(),
        &[
            "model-server",
            "--data-dir",
            data3.to_str().context("UTF-8")?,
            "--checkpoint",
            checkpoint,
            "--retrain-every",
            &every,
            "--min-transitions",
            &every,
        ],
    )?;
    let transitions = recorded_transitions(turnaround_transitions)?;
    let (turnaround, retrain_s, fit_s) = runtime.block_on(async {
        let probe = Probe::open(&ports3.client()).await?;
        probe
            .wait_for(
                "the model-server's stats",
                Duration::from_secs(60),
                &mut [&mut server],
                |s| s.stats.contains_key("model-server"),
            )
            .await?;
        for t in &transitions {
            probe
                .session
                .put(keys::transition("r0"), t.encode_to_vec())
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .await
                .map_err(|e| anyhow::anyhow!("{e}"))?;
        }
        let sent = Instant::now();
        let retrained = |s: &crate::services::launch::Seen| {
            s.stats
                .get("model-server")
                .is_some_and(|st| st.counters.get("retrains").copied().unwrap_or(0) >= 1)
        };
        probe
            .wait_for(
                "a retrain",
                Duration::from_secs(600),
                &mut [&mut server],
                retrained,
            )
            .await?;
        // An update, if the retrained model was better, arrives before the stats that count it.
        let seen = probe.seen();
        let turnaround = seen
            .updates
            .first()
            .map(|(t, _, _)| t.duration_since(sent).as_secs_f64());
        let stats = seen.stats.get("model-server");
        Ok::<_, anyhow::Error>((
            turnaround,
            gauge(stats, "last_retrain_s"),
            gauge(stats, "last_fit_s"),
        ))
    })?;
    report.model_update_turnaround_s = turnaround;
    report.retrain_s = retrain_s;
    report.fit_s = fit_s;
    Ok(report)
}

/// `n` transitions of random actions from the simulator, as the sim would publish them.
fn recorded_transitions(n: usize) -> Result<Vec<proto::Transition>> {
    let mut env = RobotEnv::new(EnvConfig::default())?;
    let mut policy = RandomPolicy::new(7);
    let mut stamper = Stamper::new("bench");
    let (mut episode, mut step) = (0u64, 0u64);
    let mut observation = env.reset(0);
    let mut out = Vec::with_capacity(n);
    for sequence in 0..n as u64 {
        let action = policy.act(&observation, step);
        let result = env.step(&action)?;
        let meta = |step, fallen| StateMeta {
            sim_time_s: 0.0,
            episode,
            episode_step: step,
            fallen,
        };
        out.push(proto::Transition {
            header: Some(stamper.header_at(sequence)),
            robot_id: "r0".into(),
            state: Some(state_message(
                stamper.header_at(sequence),
                "r0",
                &observation,
                meta(step, false),
            )),
            action: action.to_vec(),
            next_state: Some(state_message(
                stamper.header_at(sequence + 1),
                "r0",
                &result.observation,
                meta(step + 1, result.done),
            )),
            safe_action: false,
        });
        step += 1;
        observation = result.observation;
        if result.done || step == 300 {
            episode += 1;
            step = 0;
            observation = env.reset(episode);
        }
    }
    Ok(out)
}
