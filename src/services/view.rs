//! `hobble view`: a MuJoCo viewer window ([`crate::render::viewer`]) driven by one robot's
//! States on the bus, its broken motors' links red. The window lives on the calling thread
//! (winit's rule: the main thread); the bus's callback hands it the newest state, and states
//! that arrive between two frames are skipped, not queued.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{anyhow, bail, Result};

use crate::bus::codec::observation_of;
use crate::bus::{decode, keys, proto, BusConfig};
use crate::render::caption::damage_words;
use crate::render::viewer::LiveViewer;
use crate::render::RobotPose;

#[derive(Debug, Clone)]
pub struct ViewOptions {
    pub robot: String,
    /// The MJCF the sim runs (`None`: the quadruped compiled into hobble).
    pub asset: Option<PathBuf>,
    /// Close the window after this long (`None`: when the user closes it).
    pub duration: Option<Duration>,
    /// Frames drawn per second.
    pub fps: f64,
}

/// What a viewing session saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ViewReport {
    /// States that decoded.
    pub received: u64,
    /// States drawn (the newest at each frame).
    pub shown: u64,
    /// Messages on the robot's state key that did not decode, or held a NaN or wrong sizes.
    pub refused: u64,
}

#[derive(Debug, Default)]
struct Latest {
    /// The newest pose not drawn yet (a frame takes it).
    pose: Option<RobotPose>,
    received: u64,
    refused: u64,
}

fn lock(latest: &Mutex<Latest>) -> std::sync::MutexGuard<'_, Latest> {
    latest.lock().unwrap_or_else(|p| p.into_inner())
}

/// Opens the window and shows `options.robot` until the window is closed or the duration ends.
pub fn run(bus: &BusConfig, options: &ViewOptions) -> Result<ViewReport> {
    if !(options.fps.is_finite() && options.fps > 0.0) {
        bail!("--fps must be a positive number, not {}", options.fps);
    }
    keys::validate_name("--robot", &options.robot).map_err(|e| anyhow!(e))?;
    let runtime = super::runtime()?;
    let mut viewer = LiveViewer::open(
        options.asset.as_deref(),
        &format!("hobble view: {}", options.robot),
    )?;
    let links = viewer.links().clone();
    let motor_names: Vec<String> = links.motor_names().into_iter().map(String::from).collect();
    let latest = Arc::new(Mutex::new(Latest::default()));
    let key = keys::state(&options.robot);
    let (session, subscriber) = runtime.block_on(async {
        let session = bus.open().await?;
        let latest = latest.clone();
        let subscriber = session
            .declare_subscriber(&key)
            .callback(move |sample| {
                let pose = decode::<proto::State>(&sample.payload().to_bytes())
                    .and_then(|state| Ok((observation_of(&state)?, state.sim_time_s)));
                let mut latest = lock(&latest);
                match pose {
                    Ok((observation, t)) => {
                        latest.received += 1;
                        latest.pose = Some(RobotPose {
                            t,
                            qpos: links.qpos_of_observation(&observation.state),
                            health: observation.damage,
                            velocity: [
                                observation.state[7],
                                observation.state[8],
                                observation.state[9],
                            ],
                        });
                    }
                    Err(_) => latest.refused += 1,
                }
            })
            .await
            .map_err(|e| anyhow!("subscribing to {key}: {e}"))?;
        anyhow::Ok((session, subscriber))
    })?;
    tracing::info!(robot = %options.robot, "viewing {key}");

    let began = Instant::now();
    let frame = Duration::from_secs_f64(1.0 / options.fps);
    let mut shown = 0;
    let mut damage = None;
    let outcome = loop {
        if !viewer.running() || options.duration.is_some_and(|d| began.elapsed() >= d) {
            break Ok(());
        }
        let started = Instant::now();
        let pose = lock(&latest).pose.take();
        if let Some(pose) = &pose {
            shown += 1;
            if damage.as_ref() != Some(&pose.health) {
                damage = Some(pose.health.clone());
                tracing::info!(robot = %options.robot, "damage: {}", damage_words(&pose.health, &motor_names));
            }
        }
        if let Err(e) = viewer.show(pose.as_ref()) {
            break Err(e);
        }
        std::thread::sleep(frame.saturating_sub(started.elapsed()));
    };
    runtime.block_on(async move {
        drop(subscriber);
        session.close().await.ok();
    });
    outcome?;
    let latest = lock(&latest);
    let report = ViewReport {
        received: latest.received,
        shown,
        refused: latest.refused,
    };
    tracing::info!(
        robot = %options.robot,
        "states received {}, drawn {}, refused {}",
        report.received,
        report.shown,
        report.refused
    );
    Ok(report)
}
