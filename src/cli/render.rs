use std::path::PathBuf;

use anyhow::{bail, Context, Result};

use crate::render::sources::{mcap_clips, physics_clips, EpisodeFilter};
use crate::render::{grid_of, open_video, render_clips, CameraView, SceneRenderer, Timing};
use crate::sim::Damage;

#[derive(Debug, clap::Args)]
#[command(group(clap::ArgGroup::new("source").required(true).args(["physics", "mcap"])))]
pub struct RenderArgs {
    /// physics.csv of `hobble evaluate --full-state` (each episode's qpos, qvel, damage).
    #[arg(long)]
    pub physics: Option<PathBuf>,
    /// An MCAP recording of the bus (`hobble record`, `deploy/run --record`).
    #[arg(long)]
    pub mcap: Option<PathBuf>,
    /// physics.csv: the episodes of this controller (mpc, gait, ...).
    #[arg(long, requires = "physics")]
    pub controller: Option<String>,
    /// physics.csv: the episodes of this damage case (spec syntax: `none`, `1`, `0,5`).
    #[arg(long, requires = "physics")]
    pub damage: Option<Damage>,
    #[arg(long, requires = "physics")]
    pub seed: Option<u64>,
    /// MCAP: this robot's states only (default: every robot in the recording).
    #[arg(long, requires = "mcap")]
    pub robot: Option<String>,
    /// Every chosen episode (or robot) side by side in a grid; without it, the first alone.
    #[arg(long)]
    pub grid: bool,
    /// Video file: .gif (written in process), .mp4 or .webm (through ffmpeg if installed).
    #[arg(long)]
    pub out: PathBuf,
    /// Picture size of one clip, pixels (at most the MJCF's offscreen buffer, 1280x720).
    #[arg(long, default_value_t = 480)]
    pub width: usize,
    #[arg(long, default_value_t = 360)]
    pub height: usize,
    /// Frames per second of the video; 25 shows every control step.
    #[arg(long, default_value_t = 25.0)]
    pub fps: f64,
    /// Start this many seconds into the run.
    #[arg(long, default_value_t = 0.0)]
    pub from_s: f64,
    /// Show at most this many seconds.
    #[arg(long)]
    pub for_s: Option<f64>,
    /// Camera azimuth, degrees: 90 looks along +y from the robot's right side (it crosses the
    /// picture left to right), -90 from its left side.
    #[arg(long, default_value_t = CameraView::default().azimuth, allow_hyphen_values = true)]
    pub azimuth: f64,
    /// Camera elevation, degrees (negative: looking down).
    #[arg(long, default_value_t = CameraView::default().elevation, allow_hyphen_values = true)]
    pub elevation: f64,
    /// Camera distance from the torso, m.
    #[arg(long, default_value_t = CameraView::default().distance)]
    pub distance: f64,
    /// The MJCF the run simulated (default: the quadruped compiled into hobble).
    #[arg(long)]
    pub asset: Option<PathBuf>,
}

pub fn run(args: RenderArgs) -> Result<()> {
    if !(args.fps > 0.0 && args.fps <= 100.0) {
        bail!("--fps {} must lie in (0, 100]", args.fps);
    }
    let view = CameraView {
        azimuth: args.azimuth,
        elevation: args.elevation,
        distance: args.distance,
        ..CameraView::default()
    };
    let mut scene = SceneRenderer::new(args.asset.as_deref(), args.width, args.height, view)?;
    let mut clips = if let Some(path) = &args.physics {
        let filter = EpisodeFilter {
            controller: args.controller.clone(),
            damage: args.damage.clone(),
            seed: args.seed,
        };
        physics_clips(path, &filter, scene.links().motor_count())?
    } else {
        let path = args.mcap.as_ref().context("--physics or --mcap")?;
        let (clips, refused) = mcap_clips(path, args.robot.as_deref(), &|state| {
            scene.qpos_of_observation(state)
        })?;
        if refused > 0 {
            eprintln!("render: {refused} states in the recording did not decode; skipped");
        }
        clips
    };
    if !args.grid && clips.len() > 1 {
        eprintln!(
            "render: {} runs match; showing `{}` (--grid shows them all side by side)",
            clips.len(),
            clips[0].title
        );
        clips.truncate(1);
    }
    const MAX_TILES: usize = 16;
    if clips.len() > MAX_TILES {
        bail!(
            "{} runs in one grid; choose at most {MAX_TILES} (--controller, --damage, --seed)",
            clips.len()
        );
    }
    let (columns, rows) = grid_of(clips.len());
    let timing = Timing {
        fps: args.fps,
        from_s: args.from_s,
        for_s: args.for_s,
    };
    let mut sink = open_video(
        &args.out,
        columns * args.width,
        rows * args.height,
        args.fps,
    )?;
    let began = std::time::Instant::now();
    let frames = render_clips(&clips, timing, &mut scene, sink.as_mut())?;
    sink.finish()?;
    println!(
        "render: {frames} frames of {} run(s), {}x{} at {} fps, in {:.1} s -> {}",
        clips.len(),
        columns * args.width,
        rows * args.height,
        args.fps,
        began.elapsed().as_secs_f64(),
        args.out.display()
    );
    Ok(())
}
