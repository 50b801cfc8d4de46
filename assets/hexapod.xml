<!--
  hobble hexapod: a torso, six thighs, six calves; 12 hinge joints (hip + knee per leg, both
  pitching about the body y axis, as on the quadruped) and 12 torque motors. The second robot of
  issue 18: what the rest of hobble must handle without quadruped constants.

  Units SI. Physics timestep 0.004 s (implicitfast), as assets/quadruped.xml; the same link
  dimensions, joint limits, motors (ctrl in [-1, 1] x gear 8 N m), lock constraints and stand pose
  (hip 0.6, knee -1.2 rad: each foot under its hip, knee backward, torso ~0.36 m high). The torso is
  longer (0.8 m) and heavier (5.5 kg) to carry three pairs of legs.

  Motor order (= actuator order = damage-vector order):
    0 fl_hip  1 fl_knee  2 fr_hip  3 fr_knee  4 ml_hip  5 ml_knee
    6 mr_hip  7 mr_knee  8 hl_hip  9 hl_knee 10 hr_hip 11 hr_knee
  (f/m/h = fore/middle/hind, l/r = left/right; left is +y, forward is +x).
-->
<mujoco model="hobble_hexapod">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.004" integrator="implicitfast" gravity="0 0 -9.81"/>
  <visual>
    <global offwidth="1280" offheight="720"/>
  </visual>

  <default>
    <joint type="hinge" axis="0 1 0" damping="0.3" armature="0.01" frictionloss="0.4"/>
    <geom contype="1" conaffinity="1" friction="1.0 0.02 0.005" solref="0.01 1" solimp="0.9 0.95 0.001"/>
    <motor ctrlrange="-1 1" ctrllimited="true" gear="8"/>
    <default class="thigh">
      <geom type="capsule" size="0.022" fromto="0 0 0 0 0 -0.2" rgba="0.3 0.6 0.4 1" mass="0.45"/>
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
      <light name="follow" mode="trackcom" directional="true" pos="0.5 0.5 3" dir="-0.15 -0.15 -1" diffuse="0.4 0.4 0.4"/>
      <geom name="torso" type="box" size="0.4 0.15 0.045" mass="5.5" rgba="0.55 0.75 0.3 1"/>
      <site name="imu" pos="0 0 0" size="0.01"/>

      <body name="fl_thigh" pos="0.28 0.18 0">
        <joint name="fl_hip" class="thigh"/>
        <geom class="thigh"/>
        <body name="fl_calf" pos="0 0 -0.2">
          <joint name="fl_knee" class="calf"/>
          <geom class="calf"/>
          <geom name="fl_foot" class="foot"/>
        </body>
      </body>
      <body name="fr_thigh" pos="0.28 -0.18 0">
        <joint name="fr_hip" class="thigh"/>
        <geom class="thigh"/>
        <body name="fr_calf" pos="0 0 -0.2">
          <joint name="fr_knee" class="calf"/>
          <geom class="calf"/>
          <geom name="fr_foot" class="foot"/>
        </body>
      </body>
      <body name="ml_thigh" pos="0.0 0.18 0">
        <joint name="ml_hip" class="thigh"/>
        <geom class="thigh"/>
        <body name="ml_calf" pos="0 0 -0.2">
          <joint name="ml_knee" class="calf"/>
          <geom class="calf"/>
          <geom name="ml_foot" class="foot"/>
        </body>
      </body>
      <body name="mr_thigh" pos="0.0 -0.18 0">
        <joint name="mr_hip" class="thigh"/>
        <geom class="thigh"/>
        <body name="mr_calf" pos="0 0 -0.2">
          <joint name="mr_knee" class="calf"/>
          <geom class="calf"/>
          <geom name="mr_foot" class="foot"/>
        </body>
      </body>
      <body name="hl_thigh" pos="-0.28 0.18 0">
        <joint name="hl_hip" class="thigh"/>
        <geom class="thigh"/>
        <body name="hl_calf" pos="0 0 -0.2">
          <joint name="hl_knee" class="calf"/>
          <geom class="calf"/>
          <geom name="hl_foot" class="foot"/>
        </body>
      </body>
      <body name="hr_thigh" pos="-0.28 -0.18 0">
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
    <exclude body1="torso" body2="ml_thigh"/>
    <exclude body1="torso" body2="mr_thigh"/>
    <exclude body1="torso" body2="hl_thigh"/>
    <exclude body1="torso" body2="hr_thigh"/>
  </contact>

  <equality>
    <joint name="lock_fl_hip" joint1="fl_hip" active="false"/>
    <joint name="lock_fl_knee" joint1="fl_knee" active="false"/>
    <joint name="lock_fr_hip" joint1="fr_hip" active="false"/>
    <joint name="lock_fr_knee" joint1="fr_knee" active="false"/>
    <joint name="lock_ml_hip" joint1="ml_hip" active="false"/>
    <joint name="lock_ml_knee" joint1="ml_knee" active="false"/>
    <joint name="lock_mr_hip" joint1="mr_hip" active="false"/>
    <joint name="lock_mr_knee" joint1="mr_knee" active="false"/>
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
    <motor name="ml_hip" joint="ml_hip"/>
    <motor name="ml_knee" joint="ml_knee"/>
    <motor name="mr_hip" joint="mr_hip"/>
    <motor name="mr_knee" joint="mr_knee"/>
    <motor name="hl_hip" joint="hl_hip"/>
    <motor name="hl_knee" joint="hl_knee"/>
    <motor name="hr_hip" joint="hr_hip"/>
    <motor name="hr_knee" joint="hr_knee"/>
  </actuator>

  <keyframe>
    <key name="stand" qpos="0 0 0.37 1 0 0 0  0.6 -1.2 0.6 -1.2 0.6 -1.2 0.6 -1.2 0.6 -1.2 0.6 -1.2"/>
  </keyframe>
</mujoco>
