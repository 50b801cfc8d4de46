//! Videos of the robot (`hobble render`): MuJoCo's offscreen renderer over headless EGL, the
//! camera following the torso, broken motors' links in red (the paper's Fig. 1), a caption with
//! the time, the speed, the distance and a top-view damage diagram.
//!
//! - [`sources`]: the poses of a run, from `hobble evaluate --full-state`'s physics.csv or from an
//!   MCAP recording of the bus (`hobble record`);
//! - [`scene`]: one picture per pose;
//! - [`caption`]: the overlay, drawn into the picture;
//! - [`video`]: GIF (pure Rust, the default) or MP4/WebM through ffmpeg when it is installed;
//! - [`viewer`] (feature `viewer`): a live MuJoCo viewer window for `hobble view`.
//!
//! Several clips (e.g. Fig. 1's nine trot runs) play side by side in one video, in a grid.

pub mod caption;
pub mod scene;
pub mod sources;
pub mod video;
#[cfg(feature = "viewer")]
pub mod viewer;

pub use scene::{CameraView, LinkColour, RenderError, RobotLinks, SceneRenderer};
pub use video::{open_video, FrameSink, VideoError};

/// An RGB picture, rows top to bottom, 3 bytes per pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

impl Image {
    pub fn filled(width: usize, height: usize, rgb: [u8; 3]) -> Self {
        Self {
            width,
            height,
            rgb: rgb.repeat(width * height),
        }
    }

    /// Copies `tile` in with its top-left corner at (`x`, `y`); what falls outside is cut.
    pub fn blit(&mut self, tile: &Image, x: usize, y: usize) {
        let columns = tile.width.min(self.width.saturating_sub(x));
        for row in 0..tile.height.min(self.height.saturating_sub(y)) {
            let to = ((y + row) * self.width + x) * 3;
            let from = row * tile.width * 3;
            self.rgb[to..to + columns * 3].copy_from_slice(&tile.rgb[from..from + columns * 3]);
        }
    }
}

/// The robot at one time of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotPose {
    /// Seconds since the clip's first pose.
    pub t: f64,
    /// MuJoCo's qpos (free joint first).
    pub qpos: Vec<f64>,
    /// Per motor: 1 healthy, 0 dead or locked, k weak(k).
    pub health: Vec<f64>,
    /// Torso velocity, world frame, m/s.
    pub velocity: [f64; 3],
}

/// One run to show: a title for its caption and its poses in time order.
#[derive(Debug, Clone, PartialEq)]
pub struct Clip {
    pub title: String,
    pub poses: Vec<RobotPose>,
}

impl Clip {
    /// The pose shown at `t`: the last one at or before it (the first before the clip starts,
    /// the last after it ends).
    pub fn pose_at(&self, t: f64) -> Option<&RobotPose> {
        let after = self.poses.partition_point(|p| p.t <= t + 1e-9);
        self.poses.get(after.saturating_sub(1))
    }

    pub fn duration(&self) -> f64 {
        self.poses.last().map_or(0.0, |p| p.t)
    }
}

/// Which part of the clips to show, how often.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Timing {
    pub fps: f64,
    pub from_s: f64,
    /// `None`: to the end of the longest clip.
    pub for_s: Option<f64>,
}

/// Frame times: every 1/fps s from `from_s` to the end, both ends included.
pub fn frame_times(clips: &[Clip], timing: Timing) -> Vec<f64> {
    let end = clips.iter().map(Clip::duration).fold(0.0, f64::max);
    let end = timing.for_s.map_or(end, |d| end.min(timing.from_s + d));
    if timing.fps.is_nan() || timing.fps <= 0.0 || end < timing.from_s {
        return Vec::new();
    }
    let count = ((end - timing.from_s) * timing.fps + 1e-6).floor() as usize + 1;
    (0..count)
        .map(|k| timing.from_s + k as f64 / timing.fps)
        .collect()
}

/// Grid for `n` tiles: columns, rows (as square as it goes, wider than tall).
pub fn grid_of(n: usize) -> (usize, usize) {
    let columns = (n as f64).sqrt().ceil().max(1.0) as usize;
    (columns, n.div_ceil(columns).max(1))
}

/// Renders every clip side by side, frame by frame, into `sink`; returns the frames written.
pub fn render_clips(
    clips: &[Clip],
    timing: Timing,
    scene: &mut SceneRenderer,
    sink: &mut dyn FrameSink,
) -> Result<usize, anyhow::Error> {
    let (tile_width, tile_height) = scene.size();
    let (columns, rows) = grid_of(clips.len());
    let times = frame_times(clips, timing);
    for &t in &times {
        let mut frame = Image::filled(columns * tile_width, rows * tile_height, [255, 255, 255]);
        for (i, clip) in clips.iter().enumerate() {
            let Some(pose) = clip.pose_at(t) else {
                continue;
            };
            let mut tile = scene.render(pose)?;
            caption::draw(&mut tile, &clip.title, pose, scene.links());
            frame.blit(
                &tile,
                (i % columns) * tile_width,
                (i / columns) * tile_height,
            );
        }
        sink.push(&frame)?;
    }
    Ok(times.len())
}

#[cfg(test)]
mod tests;
