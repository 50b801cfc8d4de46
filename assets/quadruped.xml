<!--
  hobble quadruped: a torso, four thighs, four calves; 8 hinge joints (hip + knee per leg, both
  pitching about the body y axis) and 8 torque motors.

  Units SI. Physics timestep 0.004 s (implicitfast integrator); hobble's environment runs its motor
  servo at that rate and steps 10 physics steps per control action: a control period of 0.04 s
  (25 Hz). Both numbers are read from here by the environment (timestep) and its config (frame skip).

  Motor order (= actuator order = damage-vector order):
    0 fl_hip  1 fl_knee  2 fr_hip  3 fr_knee  4 hl_hip  5 hl_knee  6 hr_hip  7 hr_knee
  (f/h = fore/hind, l/r = left/right; left is +y, forward is +x).

  Motors are plain torque motors (ctrl in [-1, 1] times gear = 8 N m peak); the joint-target servo
  that turns an action into a torque runs in hobble (like a motor driver), so damage acts exactly on
  the torque a motor delivers. Each joint has a disabled equality constraint: enabling it holds the
  joint at a given angle, which is how a *locked* (blocked) motor is simulated.

  Joint angle 0 = leg straight down. The stand pose (hip 0.6, knee -1.2 rad) puts each foot under
  its hip with the knee pointing backward; the torso then stands ~0.36 m high.
-->
<mujoco model="hobble_quadruped">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" integrator="implicitfast" gravity="0 0 -9.81"/>
  <!-- Rendering only (`hobble render`): no effect on the physics. -->
  <visual>
    <global offwidth="1280" offheight="720"/>
  </visual>

  <default>
    <joint type="hinge" axis="0 1 0" damping="0.3" armature="0.01" frictionloss="0.4"/>
    <geom contype="1" conaffinity="1" friction="1.0 0.02 0.005" solref="0.01 1" solimp="0.9 0.95 0.001"/>
    <motor ctrlrange="-1 1" ctrllimited="true" gear="8"/>
    <default class="thigh">
      <geom type="capsule" size="0.022" fromto="0 0 0 0 0 -0.2" rgba="0.25 0.45 0.75 1" mass="0.45"/>
      <joint range="-0.7 1.9"/>
    </default>
    <default class="calf">
      <geom type="capsule" size="0.016" fromto="0 0 0 0 0 -0.2" rgba="0.3 0.3 0.35 1" mass="0.2"/>
      <joint range="-2.5 -0.15"/>
    </default>
    <default class="foot">
      <geom type="sphere" size="0.022" pos="0 0 -0.2" rgba="0.1 0.1 0.1 1" mass="0.05" friction="1.1 0.02 0.005"/>
    </default>
    <equality solref="0.005 1"/>
  </default>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.55 0.7 0.88" rgb2="0.95 0.96 1" width="256" height="256"/>
    <texture name="grid" type="2d" builtin="checker" width="256" height="256" rgb1="0.82 0.82 0.8" rgb2="0.62 0.62 0.6"/>
    <material name="grid" texture="grid" texrepeat="40 40"/>
  </asset>

  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true" castshadow="false" diffuse="0.35 0.35 0.35"/>
    <geom name="floor" type="plane" size="50 50 0.1" material="grid" friction="1.0 0.02 0.005"/>

    <body name="torso" pos="0 0 0.38">
      <freejoint name="root"/>
      <!-- Follows the torso so that its shadow stays inside the shadow map (rendering only). -->
      <light name="follow" mode="trackcom" directional="true" pos="0.5 0.5 3" dir="-0.15 -0.15 -1" diffuse="0.4 0.4 0.4"/>
      <geom name="torso" type="box" size="0.24 0.15 0.045" mass="4.0" rgba="0.85 0.55 0.2 1"/>
      <site name="imu" pos="0 0 0" size="0.01"/>

      <body name="fl_thigh" pos="0.2 0.18 0">
        <joint name="fl_hip" class="thigh"/>
        <geom class="thigh"/>
        <body name="fl_calf" pos="0 0 -0.2">
          <joint name="fl_knee" class="calf"/>
          <geom class="calf"/>
          <geom name="fl_foot" class="foot"/>
        </body>
      </body>
      <body name="fr_thigh" pos="0.2 -0.18 0">
        <joint name="fr_hip" class="thigh"/>
        <geom class="thigh"/>
        <body name="fr_calf" pos="0 0 -0.2">
          <joint name="fr_knee" class="calf"/>
          <geom class="calf"/>
          <geom name="fr_foot" class="foot"/>
        </body>
      </body>
      <body name="hl_thigh" pos="-0.2 0.18 0">
        <joint name="hl_hip" class="thigh"/>
        <geom class="thigh"/>
        <body name="hl_calf" pos="0 0 -0.2">
          <joint name="hl_knee" class="calf"/>
          <geom class="calf"/>
          <geom name="hl_foot" class="foot"/>
        </body>
      </body>
      <body name="hr_thigh" pos="-0.2 -0.18 0">
        <joint name="hr_hip" class="thigh"/>
        <geom class="thigh"/>
        <body name="hr_calf" pos="0 0 -0.2">
          <joint name="hr_knee" class="calf"/>
          <geom class="calf"/>
          <geom name="hr_foot" class="foot"/>
        </body>
      </body>
    </body>
  </worldbody>

  <contact>
    <!-- a leg's own links touch at the knee by construction -->
    <exclude body1="torso" body2="fl_thigh"/>
    <exclude body1="torso" body2="fr_thigh"/>
    <exclude body1="torso" body2="hl_thigh"/>
    <exclude body1="torso" body2="hr_thigh"/>
  </contact>

  <equality>
    <joint name="lock_fl_hip" joint1="fl_hip" active="false"/>
    <joint name="lock_fl_knee" joint1="fl_knee" active="false"/>
    <joint name="lock_fr_hip" joint1="fr_hip" active="false"/>
    <joint name="lock_fr_knee" joint1="fr_knee" active="false"/>
    <joint name="lock_hl_hip" joint1="hl_hip" active="false"/>
    <joint name="lock_hl_knee" joint1="hl_knee" active="false"/>
    <joint name="lock_hr_hip" joint1="hr_hip" active="false"/>
    <joint name="lock_hr_knee" joint1="hr_knee" active="false"/>
  </equality>

  <actuator>
    <motor name="fl_hip" joint="fl_hip"/>
    <motor name="fl_knee" joint="fl_knee"/>
    <motor name="fr_hip" joint="fr_hip"/>
    <motor name="fr_knee" joint="fr_knee"/>
    <motor name="hl_hip" joint="hl_hip"/>
    <motor name="hl_knee" joint="hl_knee"/>
    <motor name="hr_hip" joint="hr_hip"/>
    <motor name="hr_knee" joint="hr_knee"/>
  </actuator>

  <keyframe>
    <key name="stand" qpos="0 0 0.37 1 0 0 0  0.6 -1.2 0.6 -1.2 0.6 -1.2 0.6 -1.2"/>
  </keyframe>
</mujoco>
