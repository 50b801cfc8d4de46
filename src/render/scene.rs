//! MuJoCo's offscreen renderer (headless EGL) looking at the robot: one picture per pose, the
//! camera following the torso, the links of broken motors painted red as in the paper's Fig. 1.
//! [`RobotLinks`] (which geoms and hinges belong to which motor) serves the live viewer too.

use std::path::Path;

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use super::{Image, RobotPose};
use crate::robot::RobotDescription;
use crate::sim::env::load_robot;

/// Where the camera sits relative to the torso.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CameraView {
    /// Distance from the point looked at, m.
    pub distance: f64,
    /// Degrees about the vertical, MuJoCo's convention: the camera looks along (cos, sin) of it,
    /// so 90 looks along +y from the robot's right side (it walks left to right across the
    /// picture) and -90 from its left side.
    pub azimuth: f64,
    /// Degrees above the horizon, negative looking down.
    pub elevation: f64,
    /// Height of the point looked at, m: fixed, so the torso's bobbing moves the robot in the
    /// picture and not the world.
    pub lookat_height: f64,
}

impl Default for CameraView {
    fn default() -> Self {
        Self {
            distance: 2.2,
            azimuth: 120.0,
            elevation: -25.0,
            lookat_height: 0.2,
        }
    }
}

/// Colour of a link whose motor is at health 0 (dead or locked).
const BROKEN_RGBA: [f32; 4] = [0.9, 0.08, 0.08, 1.0];

/// Where each motor's hinge and link are in the robot's MJCF: what the offscreen renderer and
/// the live viewer need to pose the robot from a bus state and to paint its broken motors, and
/// what the caption's top view needs to place the motors. Built from the robot's description, so
/// it serves any robot hobble drives.
#[derive(Debug, Clone)]
pub struct RobotLinks {
    /// Per motor, in the description's (actuator) order.
    motors: Vec<MotorLink>,
    /// The model's reference pose, for the qpos entries a state does not give.
    qpos0: Vec<f64>,
    /// Where the joint angles lie in a state.
    joint_angles: std::ops::Range<usize>,
}

#[derive(Debug, Clone)]
struct MotorLink {
    name: String,
    /// The geoms of the link it drives (the thigh for a hip, the calf and foot for a knee) with
    /// their own colours.
    geoms: Vec<(usize, [f32; 4])>,
    /// Its hinge's address in qpos.
    qpos: usize,
    /// Its hinge's anchor seen from above in the reference pose, relative to the torso, m: x
    /// forward, y left.
    top_view: [f64; 2],
}

impl RobotLinks {
    /// The links of `robot`, which `model` is the compiled MJCF of.
    pub fn of(model: &MjModel, robot: &RobotDescription) -> Result<Self, RenderError> {
        let source = &robot.source_name;
        let torso = model
            .name_to_id(MjtObjBase::mjOBJ_BODY, &robot.torso)
            .ok_or_else(|| RenderError::Robot(format!("{source} has no body `{}`", robot.torso)))?;
        // The reference pose (every hinge at 0), for the top view: where each hinge sits in
        // the MJCF's own layout, a leg's joints one above the other.
        let mut reference = MjData::new(model);
        reference.forward();
        let torso_at = reference.xpos()[torso];
        let mut motors = Vec::with_capacity(robot.motor_count());
        for motor in &robot.motors {
            let joint = model
                .name_to_id(MjtObjBase::mjOBJ_JOINT, &motor.joint)
                .ok_or_else(|| {
                    RenderError::Robot(format!("{source} has no joint `{}`", motor.joint))
                })?;
            let body = model.jnt_bodyid()[joint];
            let anchor = reference.xanchor()[joint];
            motors.push(MotorLink {
                name: motor.name.clone(),
                geoms: (0..model.ngeom() as usize)
                    .filter(|&g| model.geom_bodyid()[g] == body)
                    .map(|g| (g, model.geom_rgba()[g]))
                    .collect(),
                qpos: motor.qpos,
                top_view: [anchor[0] - torso_at[0], anchor[1] - torso_at[1]],
            });
        }
        Ok(Self {
            motors,
            qpos0: model.qpos0().to_vec(),
            joint_angles: robot.state_ranges().joint_angles,
        })
    }

    /// Number of motors.
    pub fn motor_count(&self) -> usize {
        self.motors.len()
    }

    /// The motors' names in order.
    pub fn motor_names(&self) -> Vec<&str> {
        self.motors.iter().map(|m| m.name.as_str()).collect()
    }

    /// Per motor, its hinge seen from above in the reference pose (every hinge at 0) relative to
    /// the torso, m (x forward, y left).
    pub fn top_view(&self) -> Vec<[f64; 2]> {
        self.motors.iter().map(|m| m.top_view).collect()
    }

    /// MuJoCo's qpos for a state in hobble's observation layout (torso position, orientation
    /// wxyz, hinge angles in motor order), as the bus carries it. A state too short to hold the
    /// hinge angles leaves them at the reference pose.
    pub fn qpos_of_observation(&self, state: &[f64]) -> Vec<f64> {
        let mut qpos = self.qpos0.clone();
        qpos[..7].copy_from_slice(&state[..7]);
        if let Some(angles) = state.get(self.joint_angles.clone()) {
            for (motor, &angle) in self.motors.iter().zip(angles) {
                qpos[motor.qpos] = angle;
            }
        }
        qpos
    }

    /// Every link geom with its colour at `health`: its own, blended toward red as the motor
    /// weakens (red at health 0, dead or locked).
    pub fn link_colours<'a>(&'a self, health: &'a [f64]) -> impl Iterator<Item = LinkColour> + 'a {
        self.motors.iter().zip(health).flat_map(|(motor, &health)| {
            let broken = (1.0 - health.clamp(0.0, 1.0)) as f32;
            motor.geoms.iter().map(move |&(geom, own)| LinkColour {
                geom,
                rgba: std::array::from_fn(|i| own[i] + (BROKEN_RGBA[i] - own[i]) * broken),
                broken: broken > 0.0,
            })
        })
    }

    /// How many link geoms there are in all (the most covers the viewer draws).
    pub fn link_count(&self) -> usize {
        self.motors.iter().map(|m| m.geoms.len()).sum()
    }
}

/// One link geom's colour for a damage vector.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkColour {
    pub geom: usize,
    pub rgba: [f32; 4],
    /// Whether its motor is anything but healthy.
    pub broken: bool,
}

/// Puts the robot at `qpos`, still (qvel 0); the caller runs `forward()` when the colours are
/// set. A pose of the wrong size is refused.
pub(super) fn put_at_rest(
    data: &mut MjData<Box<MjModel>>,
    qpos: &[f64],
) -> Result<(), RenderError> {
    let nq = data.qpos().len();
    if qpos.len() != nq {
        return Err(RenderError::PoseSize {
            got: qpos.len(),
            expected: nq,
        });
    }
    data.qpos_mut().copy_from_slice(qpos);
    data.qvel_mut().fill(0.0);
    Ok(())
}

/// The robot's MJCF with a renderer attached.
pub struct SceneRenderer {
    data: MjData<Box<MjModel>>,
    renderer: MjRenderer,
    view: CameraView,
    links: RobotLinks,
    width: usize,
    height: usize,
}

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    #[error("loading the robot for rendering: {0}")]
    Model(#[from] crate::sim::SimError),
    #[error("{0}")]
    Robot(String),
    #[error(
        "MuJoCo's offscreen renderer (EGL) did not start: {0}. Headless rendering needs an EGL \
         driver, e.g. Debian's libegl1 + libgl1-mesa-dri"
    )]
    Renderer(String),
    #[error(
        "a {width}x{height} picture is larger than the model's offscreen buffer \
         ({max_width}x{max_height}, <visual><global offwidth offheight> in the MJCF)"
    )]
    TooLarge {
        width: usize,
        height: usize,
        max_width: usize,
        max_height: usize,
    },
    #[error("the viewer window: {0}")]
    Viewer(String),
    #[error("a pose has {got} positions, the robot has {expected}")]
    PoseSize { got: usize, expected: usize },
}

impl SceneRenderer {
    /// `asset`: the MJCF the run simulated (`None`: the quadruped compiled into hobble).
    pub fn new(
        asset: Option<&Path>,
        width: usize,
        height: usize,
        view: CameraView,
    ) -> Result<Self, RenderError> {
        let (model, robot) = load_robot(asset)?;
        let global = &model.vis().global;
        let (max_width, max_height) = (global.offwidth as usize, global.offheight as usize);
        if width == 0 || height == 0 || width > max_width || height > max_height {
            return Err(RenderError::TooLarge {
                width,
                height,
                max_width,
                max_height,
            });
        }
        let links = RobotLinks::of(&model, &robot)?;
        let mut camera = MjvCamera::new_free(&model);
        camera.type_ = MjtCamera::mjCAMERA_FREE as i32;
        let renderer = MjRenderer::builder()
            .width(width as u32)
            .height(height as u32)
            .camera(camera)
            .build(&model)
            .map_err(|e| RenderError::Renderer(e.to_string()))?;
        Ok(Self {
            data: MjData::new(Box::new(model)),
            renderer,
            view,
            links,
            width,
            height,
        })
    }

    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// MuJoCo's qpos for a state in hobble's observation layout
    /// ([`RobotLinks::qpos_of_observation`]).
    pub fn qpos_of_observation(&self, state: &[f64]) -> Vec<f64> {
        self.links.qpos_of_observation(state)
    }

    /// The robot's motors and links.
    pub fn links(&self) -> &RobotLinks {
        &self.links
    }

    /// Draws `pose`: the robot in it, its broken motors' links red (blended for a weak motor),
    /// the camera on the torso.
    pub fn render(&mut self, pose: &RobotPose) -> Result<Image, RenderError> {
        put_at_rest(&mut self.data, &pose.qpos)?;
        for link in self.links.link_colours(&pose.health) {
            // SAFETY: only a geom's colour changes; no size, index or address does.
            unsafe { self.data.model_mut() }.geom_rgba_mut()[link.geom] = link.rgba;
        }
        self.data.forward();
        let camera = self.renderer.camera_mut();
        camera.lookat = [pose.qpos[0], pose.qpos[1], self.view.lookat_height];
        camera.distance = self.view.distance;
        camera.azimuth = self.view.azimuth;
        camera.elevation = self.view.elevation;
        self.renderer
            .sync_data(&mut self.data)
            .map_err(|e| RenderError::Renderer(e.to_string()))?;
        self.renderer
            .render()
            .map_err(|e| RenderError::Renderer(e.to_string()))?;
        let rgb = self
            .renderer
            .rgb_flat()
            .ok_or_else(|| RenderError::Renderer("RGB rendering is off".into()))?
            .to_vec();
        Ok(Image {
            width: self.width,
            height: self.height,
            rgb,
        })
    }
}
