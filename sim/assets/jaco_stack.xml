<!--
  Kinova Jaco 2 (6-DoF, non-spherical wrist, 3 fingers) stacking an orange
  block onto a pink block. Authored from the published Jaco 2 kinematics
  (base to shoulder 0.2755 m, upper arm 0.410 m, elbow offset 0.0098 m,
  forearm 0.2073 m, two wrist links of 0.0741 m with joint axes at 60 degrees,
  wrist to hand centre 0.160 m) using primitives only.

  Actuators are velocity servos written as `general` actuators:
    force = kv * (vmax * ctrl - qvel),  ctrl in [-1, 1]
  so a command of 1 asks for `vmax` rad/s (0.8 for the big joints, 1.2 for
  the wrist, 3.0 for the fingers), clipped to the joint's torque limit.

  Collision groups (contype / conaffinity bits): bit 0 = table and blocks,
  bit 1 = arm. Arm geoms do not collide with each other; the links next to
  the base collide with nothing.

  Control runs at 20 Hz: timestep 0.005 s, 10 substeps per control step
  (chosen in sim::stack, not here).
-->
<mujoco model="jaco_stack">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" integrator="Euler" cone="pyramidal"/>
  <size njmax="400" nconmax="100"/>
  <visual>
    <map znear="0.02" zfar="20"/>
  </visual>

  <default>
    <joint damping="0.1"/>
    <geom contype="0" conaffinity="0" density="500" friction="1 0.005 0.0001"/>
    <default class="arm">
      <geom contype="2" conaffinity="0" rgba="0.15 0.15 0.17 1"/>
    </default>
    <default class="arm_visual">
      <geom contype="0" conaffinity="0" rgba="0.15 0.15 0.17 1"/>
    </default>
    <default class="ring">
      <geom contype="0" conaffinity="0" rgba="0.55 0.55 0.6 1"/>
    </default>
    <default class="finger">
      <joint range="-0.5 1.2" damping="0.02" armature="0.005"/>
      <geom contype="2" conaffinity="0" rgba="0.25 0.25 0.28 1" density="800"/>
    </default>
    <default class="pad">
      <geom contype="2" conaffinity="0" condim="4" friction="1.0 0.02 0.001"
            rgba="0.1 0.1 0.1 1" density="800"/>
    </default>
    <default class="block">
      <geom type="box" size="0.025 0.025 0.025" contype="1" conaffinity="3"
            condim="4" friction="1 0.01 0.001" density="600"/>
    </default>
  </default>

  <worldbody>
    <light name="key" pos="0.6 0.4 1.8" dir="-0.2 -0.2 -1" directional="true"/>
    <!-- Table top: the collision surface for blocks and hand. -->
    <geom name="table" type="plane" pos="0.35 0 0" size="0.65 0.6 0.02"
          contype="1" conaffinity="2" rgba="0.62 0.56 0.48 1"/>
    <geom name="floor" type="plane" pos="0.35 0 -0.75" size="3 3 0.1"
          rgba="0.3 0.32 0.35 1"/>
    <geom name="table_apron" type="box" pos="0.35 0 -0.03" size="0.65 0.6 0.03"
          rgba="0.5 0.44 0.37 1"/>

    <camera name="agent" pos="1.25 0.62 0.85" fovy="45"
            xyaxes="-0.5589 0.8293 0 -0.4192 -0.2825 0.8628"/>
    <camera name="side" pos="0.45 -0.9 0.55" fovy="45"
            xyaxes="0.9994 0.0333 0 -0.0149 0.4468 0.8945"/>

    <body name="base" pos="0 0 0">
      <geom name="base_geom" class="arm_visual" type="cylinder" size="0.05 0.075" pos="0 0 0.075"/>
      <body name="link1" pos="0 0 0.15">
        <joint name="joint_1" axis="0 0 1" range="-6.28 6.28" armature="0.5"/>
        <geom class="arm_visual" type="capsule" fromto="0 0 0 0 0 0.1" size="0.042"/>
        <geom class="ring" type="cylinder" pos="0 0 0.005" size="0.045 0.006"/>
        <body name="link2" pos="0 0 0.1255">
          <joint name="joint_2" axis="0 1 0" range="-2.3 2.3" armature="1.0"/>
          <geom class="arm_visual" type="cylinder" fromto="0 -0.045 0 0 0.045 0" size="0.042"/>
          <geom name="upper_arm" class="arm" type="capsule" fromto="0 0 0 0 0 0.41" size="0.035"/>
          <body name="link3" pos="0 0.0098 0.41">
            <joint name="joint_3" axis="0 1 0" range="-2.8 2.8" armature="0.5"/>
            <geom class="ring" type="cylinder" fromto="0 -0.04 0 0 0.04 0" size="0.038"/>
            <geom name="forearm" class="arm" type="capsule" fromto="0 0 0 0 0 0.2073" size="0.03"/>
            <body name="link4" pos="0 0 0.2073">
              <joint name="joint_4" axis="0 0 1" range="-6.28 6.28" armature="0.1"/>
              <geom class="ring" type="cylinder" pos="0 0 0.005" size="0.031 0.006"/>
              <geom name="wrist_1" class="arm" type="capsule" fromto="0 0 0 0 0 0.0741" size="0.028"/>
              <body name="link5" pos="0 0 0.0741">
                <!-- 60 degrees from the wrist-1 axis -->
                <joint name="joint_5" axis="0 -0.8660 0.5" range="-6.28 6.28" armature="0.1"/>
                <geom class="ring" type="sphere" size="0.03"/>
                <geom name="wrist_2" class="arm" type="capsule" fromto="0 0 0 0 0 0.0741" size="0.027"/>
                <body name="hand" pos="0 0 0.0741">
                  <!-- 60 degrees from the wrist-2 axis: along the hand when joint_5 = 0 -->
                  <joint name="joint_6" axis="0 0 1" range="-6.28 6.28" armature="0.1"/>
                  <geom class="ring" type="cylinder" pos="0 0 0.005" size="0.029 0.006"/>
                  <geom name="palm" class="arm" type="cylinder" pos="0 0 0.05" size="0.045 0.04"/>
                  <site name="grip" pos="0 0 0.145" size="0.005" group="3"/>
                  <site name="palm_site" pos="0 0 0.09" size="0.005" group="3"/>
                  <!-- thumb, on +x; closing turns its tip towards -x -->
                  <body name="finger_1" pos="0.045 0 0.09">
                    <joint name="finger_joint_1" class="finger" axis="0 -1 0" armature="0.01"/>
                    <geom name="finger_1_link" class="finger" type="box" size="0.006 0.013 0.035" pos="0 0 0.035"/>
                    <!-- pads are tilted so that their faces are vertical when they meet a 5 cm block -->
                    <geom name="finger_1_pad" class="pad" type="box" size="0.004 0.012 0.015" pos="-0.009 0 0.055" euler="0 0.13 0"/>
                  </body>
                  <!-- two fingers on -x; closing turns their tips towards +x -->
                  <body name="finger_2" pos="-0.045 0.022 0.09">
                    <joint name="finger_joint_2" class="finger" axis="0 1 0"/>
                    <geom name="finger_2_link" class="finger" type="box" size="0.006 0.009 0.035" pos="0 0 0.035"/>
                    <geom name="finger_2_pad" class="pad" type="box" size="0.004 0.008 0.015" pos="0.009 0 0.055" euler="0 -0.13 0"/>
                  </body>
                  <body name="finger_3" pos="-0.045 -0.022 0.09">
                    <joint name="finger_joint_3" class="finger" axis="0 1 0"/>
                    <geom name="finger_3_link" class="finger" type="box" size="0.006 0.009 0.035" pos="0 0 0.035"/>
                    <geom name="finger_3_pad" class="pad" type="box" size="0.004 0.008 0.015" pos="0.009 0 0.055" euler="0 -0.13 0"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <body name="orange" pos="0.45 0.12 0.025">
      <freejoint name="orange_joint"/>
      <geom name="orange_geom" class="block" rgba="1.0 0.5 0.05 1"/>
    </body>
    <body name="pink" pos="0.45 -0.12 0.025">
      <freejoint name="pink_joint"/>
      <geom name="pink_geom" class="block" rgba="1.0 0.45 0.75 1"/>
    </body>
  </worldbody>

  <actuator>
    <general name="act_1" joint="joint_1" ctrlrange="-1 1" gainprm="32" biastype="affine" biasprm="0 0 -40" forcerange="-30 30"/>
    <general name="act_2" joint="joint_2" ctrlrange="-1 1" gainprm="80" biastype="affine" biasprm="0 0 -100" forcerange="-30 30"/>
    <general name="act_3" joint="joint_3" ctrlrange="-1 1" gainprm="32" biastype="affine" biasprm="0 0 -40" forcerange="-30 30"/>
    <general name="act_4" joint="joint_4" ctrlrange="-1 1" gainprm="9.6" biastype="affine" biasprm="0 0 -8" forcerange="-7 7"/>
    <general name="act_5" joint="joint_5" ctrlrange="-1 1" gainprm="9.6" biastype="affine" biasprm="0 0 -8" forcerange="-7 7"/>
    <general name="act_6" joint="joint_6" ctrlrange="-1 1" gainprm="9.6" biastype="affine" biasprm="0 0 -8" forcerange="-7 7"/>
    <!-- the thumb opposes two fingers: twice their strength -->
    <general name="act_finger_1" joint="finger_joint_1" ctrlrange="-1 1" gainprm="3" biastype="affine" biasprm="0 0 -1" forcerange="-2 2"/>
    <general name="act_finger_2" joint="finger_joint_2" ctrlrange="-1 1" gainprm="1.5" biastype="affine" biasprm="0 0 -0.5" forcerange="-1 1"/>
    <general name="act_finger_3" joint="finger_joint_3" ctrlrange="-1 1" gainprm="1.5" biastype="affine" biasprm="0 0 -0.5" forcerange="-1 1"/>
  </actuator>

</mujoco>
