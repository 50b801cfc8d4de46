//! A MuJoCo viewer window (mujoco-rs feature `viewer`) showing the robot in the poses it is
//! given, the links of broken motors red as in `hobble render` and the paper's Fig. 1. It knows
//! no bus: `hobble view` ([`crate::services::view`]) feeds it the states it receives.
//!
//! The viewer draws its own copy of the model, so the red is not a change of the model's colours
//! (which that copy would not see) but a cover: each broken link's geom drawn again in the
//! viewer's user scene, a little larger, at the link's pose.

use std::path::Path;

use mujoco_rs::prelude::*;
use mujoco_rs::viewer::MjViewer;

use super::scene::{put_at_rest, RobotLinks};
use super::{CameraView, RenderError, RobotPose};
use crate::sim::env::load_robot;

/// How much larger than its link a broken link's cover is drawn, so that the cover's red hides
/// the link's own colour.
const COVER_SCALE: f64 = 1.03;

/// The viewer window and the robot it shows.
pub struct LiveViewer {
    viewer: MjViewer,
    data: MjData<Box<MjModel>>,
    links: RobotLinks,
}

impl LiveViewer {
    /// Opens the window (on the calling thread, which must be the main thread: winit's rule).
    /// `asset`: the MJCF the sim runs (`None`: the quadruped compiled into hobble).
    pub fn open(asset: Option<&Path>, title: &str) -> Result<Self, RenderError> {
        let (mut model, robot) = load_robot(asset)?;
        let links = RobotLinks::of(&model, &robot)?;
        // The free camera starts at the model's centre, 1.5 extents away, and the floor makes
        // both the scene's: the robot would be a speck. Start where `hobble render` looks from,
        // on the robot at the origin.
        let view = CameraView::default();
        let stat = model.stat_mut();
        stat.center = [0.0, 0.0, view.lookat_height];
        stat.extent = view.distance / 1.5;
        let global = &mut model.vis_mut().global;
        global.azimuth = view.azimuth as f32;
        global.elevation = view.elevation as f32;
        let covers = links.link_count();
        let viewer = MjViewer::builder()
            .window_name(title.to_string())
            .max_user_geoms(covers)
            .build_passive(&model)
            .map_err(|e| {
                RenderError::Viewer(format!(
                    "{e} (a window needs a display: DISPLAY or WAYLAND_DISPLAY; on a headless \
                     machine run it under Xvfb, or use `hobble render`)"
                ))
            })?;
        Ok(Self {
            viewer,
            data: MjData::new(Box::new(model)),
            links,
        })
    }

    /// Which geoms and hinges belong to which motor, to turn bus states into poses.
    pub fn links(&self) -> &RobotLinks {
        &self.links
    }

    /// Whether the window is still open (the user has not closed it).
    pub fn running(&self) -> bool {
        self.viewer.running()
    }

    /// Puts the robot in `pose` (`None`: keeps the last one), then draws the window and handles
    /// its mouse and keyboard events.
    pub fn show(&mut self, pose: Option<&RobotPose>) -> Result<(), RenderError> {
        if let Some(pose) = pose {
            self.pose(pose)?;
        }
        self.viewer
            .render()
            .map_err(|e| RenderError::Viewer(e.to_string()))
    }

    fn pose(&mut self, pose: &RobotPose) -> Result<(), RenderError> {
        put_at_rest(&mut self.data, &pose.qpos)?;
        self.data.forward();
        let model = self.data.model();
        let covers: Vec<_> = self
            .links
            .link_colours(&pose.health)
            .filter(|link| link.broken)
            .map(|link| {
                let g = link.geom;
                (
                    MjtGeom::from(model.geom_type()[g]),
                    model.geom_size()[g].map(|s| s * COVER_SCALE),
                    self.data.geom_xpos()[g],
                    self.data.geom_xmat()[g],
                    link.rgba,
                )
            })
            .collect();
        let data = &mut self.data;
        self.viewer
            .with_state_lock(|mut state| -> Result<(), RenderError> {
                state.sync_data(data);
                let scene = state.user_scene_mut();
                scene.clear_geom();
                for (kind, size, pos, mat, rgba) in covers {
                    // SAFETY: a created geom has no material, texture or object (ids -1), so
                    // the renderer indexes nothing of the model with it.
                    unsafe {
                        scene.try_create_geom(kind, Some(size), Some(pos), Some(mat), Some(rgba))
                    }
                    .map_err(|e| RenderError::Viewer(e.to_string()))?;
                }
                Ok(())
            })
            .map_err(|_| RenderError::Viewer("the viewer's state lock is poisoned".into()))?
    }
}
