<!--
  Planar walker: torso, two legs (thigh, leg, foot), six hinge motors,
  restricted to the x-z plane by root joints rootx (slide), rootz (slide)
  and rooty (hinge). Dimensions follow the usual 2-D walker (torso 0.6 m,
  thigh 0.45 m, leg 0.5 m, foot 0.2 m). Control at 40 Hz: timestep 0.0025 s,
  10 substeps (chosen in sim::walker).
-->
<mujoco model="planar_walker">
  <compiler angle="degree" autolimits="true"/>
  <option timestep="0.0025" integrator="Euler"/>
  <visual>
    <map znear="0.02" zfar="50"/>
  </visual>
  <default>
    <joint damping="0.1" armature="0.01" limited="true" solimplimit="0 0.99 0.01"/>
    <geom contype="1" conaffinity="0" friction="0.7 0.1 0.1" rgba="0.75 0.55 0.35 1"/>
    <motor ctrlrange="-1 1" gear="100"/>
  </default>
  <worldbody>
    <geom name="floor" type="plane" size="100 2 0.1" conaffinity="1" contype="0" rgba="0.35 0.4 0.45 1"/>
    <!-- stripes on the floor so motion is visible in pixels -->
    <geom name="stripe_0" type="box" pos="2 0 0.001" size="0.25 2 0.001" contype="0" rgba="0.25 0.3 0.35 1"/>
    <geom name="stripe_1" type="box" pos="6 0 0.001" size="0.25 2 0.001" contype="0" rgba="0.25 0.3 0.35 1"/>
    <geom name="stripe_2" type="box" pos="10 0 0.001" size="0.25 2 0.001" contype="0" rgba="0.25 0.3 0.35 1"/>
    <geom name="stripe_3" type="box" pos="14 0 0.001" size="0.25 2 0.001" contype="0" rgba="0.25 0.3 0.35 1"/>
    <geom name="stripe_4" type="box" pos="-2 0 0.001" size="0.25 2 0.001" contype="0" rgba="0.25 0.3 0.35 1"/>
    <body name="torso" pos="0 0 1.3">
      <light name="light" pos="0 0 2" mode="trackcom"/>
      <camera name="side" pos="0 -2.6 0.1" xyaxes="1 0 0 0 0.21 0.98" mode="trackcom" fovy="45"/>
      <joint name="rootz" axis="0 0 1" type="slide" limited="false" armature="0" damping="0"/>
      <joint name="rootx" axis="1 0 0" type="slide" limited="false" armature="0" damping="0"/>
      <joint name="rooty" axis="0 1 0" type="hinge" limited="false" armature="0" damping="0"/>
      <geom name="torso" type="capsule" size="0.07 0.3"/>
      <body name="right_thigh" pos="0 -0.05 -0.3">
        <joint name="right_hip" axis="0 -1 0" range="-20 100"/>
        <geom name="right_thigh" type="capsule" pos="0 0 -0.225" size="0.05 0.225"/>
        <body name="right_leg" pos="0 0 -0.7">
          <joint name="right_knee" pos="0 0 0.25" axis="0 -1 0" range="-150 0"/>
          <geom name="right_leg" type="capsule" size="0.04 0.25"/>
          <body name="right_foot" pos="0.06 0 -0.25">
            <joint name="right_ankle" pos="-0.06 0 0" axis="0 -1 0" range="-45 45"/>
            <geom name="right_foot" type="capsule" zaxis="1 0 0" size="0.04 0.1"/>
          </body>
        </body>
      </body>
      <body name="left_thigh" pos="0 0.05 -0.3">
        <joint name="left_hip" axis="0 -1 0" range="-20 100"/>
        <geom name="left_thigh" type="capsule" pos="0 0 -0.225" size="0.05 0.225" rgba="0.6 0.45 0.3 1"/>
        <body name="left_leg" pos="0 0 -0.7">
          <joint name="left_knee" pos="0 0 0.25" axis="0 -1 0" range="-150 0"/>
          <geom name="left_leg" type="capsule" size="0.04 0.25" rgba="0.6 0.45 0.3 1"/>
          <body name="left_foot" pos="0.06 0 -0.25">
            <joint name="left_ankle" pos="-0.06 0 0" axis="0 -1 0" range="-45 45"/>
            <geom name="left_foot" type="capsule" zaxis="1 0 0" size="0.04 0.1" rgba="0.6 0.45 0.3 1"/>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="right_hip" joint="right_hip"/>
    <motor name="right_knee" joint="right_knee"/>
    <motor name="right_ankle" joint="right_ankle"/>
    <motor name="left_hip" joint="left_hip"/>
    <motor name="left_knee" joint="left_knee"/>
    <motor name="left_ankle" joint="left_ankle"/>
  </actuator>
</mujoco>
