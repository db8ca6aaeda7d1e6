<!--
  clbench peg insertion: a PR2-like 7-DoF arm holding a rigid peg above a square hole.

  Written for clbench from the published facts of the GPS peg task (joint table, link
  lengths, peg and hole dimensions, simulation options); the link shapes and hence the link
  masses are our own primitive-geom approximation (the shoulder body is ~24 kg, as in the
  GPS model).  Only the peg collides (contype 2 / conaffinity 1) with the hole parts
  (contype 1 / conaffinity 1); arm links have contype = conaffinity = 0.

  Conditions move the arm base: body "r_shoulder_pan_link" (body 1) gets body_pos += offset.
  The target (peg tip at the hole bottom) is fixed in the world at (0, 0.3, -0.5).
-->
<mujoco model="clbench_peg">
  <compiler angle="radian" inertiafromgeom="true" autolimits="false"/>
  <option timestep="0.01" gravity="0 0 0" integrator="Euler" iterations="20"/>

  <default>
    <joint armature="0.04" damping="1" limited="true"/>
    <geom friction=".5 .1 .1" margin="0.002" condim="1" contype="0" conaffinity="0"
          density="1000" rgba="0.6 0.6 0.65 1"/>
    <motor gear="1" ctrlrange="-100 100" ctrllimited="true"/>
    <default class="hole">
      <geom type="box" contype="1" conaffinity="1" rgba="0.45 0.35 0.25 1"/>
    </default>
  </default>

  <worldbody>
    <!-- the arm base: conditions shift this body -->
    <body name="r_shoulder_pan_link" pos="0 -0.188 0">
      <joint name="r_shoulder_pan_joint" type="hinge" axis="0 0 1" range="-2.2854 1.7146" damping="10"/>
      <geom name="pan_column" type="capsule" fromto="0 0 -0.4 0 0 0.15" size="0.1"/>
      <geom name="pan_head" type="box" pos="0 0 0.2" size="0.08 0.08 0.05"/>

      <body name="r_shoulder_lift_link" pos="0.1 0 0">
        <joint name="r_shoulder_lift_joint" type="hinge" axis="0 1 0" range="-0.5236 1.3963" damping="10"/>
        <geom name="lift_hub" type="capsule" fromto="0 -0.1 0 0 0.1 0" size="0.1"/>

        <body name="r_upper_arm_roll_link" pos="0 0 0">
          <joint name="r_upper_arm_roll_joint" type="hinge" axis="1 0 0" range="-3.9 0.8" damping="0.1"/>
          <geom name="upper_arm" type="capsule" fromto="0.05 0 0 0.35 0 0" size="0.06"/>

          <body name="r_elbow_flex_link" pos="0.4 0 0">
            <joint name="r_elbow_flex_joint" type="hinge" axis="0 1 0" range="-2.3213 0" damping="1"/>
            <geom name="elbow_hub" type="capsule" fromto="0 -0.05 0 0 0.05 0" size="0.06"/>

            <body name="r_forearm_roll_link" pos="0 0 0">
              <joint name="r_forearm_roll_joint" type="hinge" axis="1 0 0" limited="false" damping="0.1"/>
              <geom name="forearm" type="capsule" fromto="0.05 0 0 0.29 0 0" size="0.05"/>

              <body name="r_wrist_flex_link" pos="0.321 0 0">
                <joint name="r_wrist_flex_joint" type="hinge" axis="0 1 0" range="-2.094 0" damping="0.1"/>
                <geom name="wrist_hub" type="capsule" fromto="0 -0.03 0 0 0.03 0" size="0.03"/>

                <body name="r_wrist_roll_link" pos="0 0 0">
                  <joint name="r_wrist_roll_joint" type="hinge" axis="1 0 0" limited="false" damping="0.1"/>
                  <geom name="palm" type="box" pos="0.08 0 0" size="0.06 0.03 0.025"/>

                  <!-- tool frame 0.18 beyond the wrist; the peg lies along its z axis -->
                  <body name="r_gripper_tool_frame" pos="0.18 0 0">
                    <geom name="peg" type="cylinder" size="0.028 0.15" density="2000"
                          contype="2" conaffinity="1" rgba="0.2 0.5 0.8 1"/>
                    <site name="leg_bottom" pos="0 0 -0.15" size="0.01"/>
                    <site name="leg_top" pos="0 0 0.15" size="0.01"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- the hole: floor top at z = -0.5, walls up to z = -0.4, opening 0.066 x 0.066 at (0, 0.3) -->
    <body name="hole" pos="0 0 0">
      <geom name="floor" class="hole" pos="0 0.3 -0.55" size="0.3 0.3 0.05"/>
      <geom name="wall_xp" class="hole" pos="0.1165 0.3 -0.45" size="0.0835 0.2 0.05"/>
      <geom name="wall_xn" class="hole" pos="-0.1165 0.3 -0.45" size="0.0835 0.2 0.05"/>
      <geom name="wall_yp" class="hole" pos="0 0.4165 -0.45" size="0.033 0.0835 0.05"/>
      <geom name="wall_yn" class="hole" pos="0 0.1835 -0.45" size="0.033 0.0835 0.05"/>
      <!-- guide plates, tilted so their tops lean outwards: a funnel for the peg -->
      <geom name="guide_xp" class="hole" pos="0.034 0.3 -0.47" size="0.003 0.01 0.05" euler="0 0.05 0"/>
      <geom name="guide_xn" class="hole" pos="-0.034 0.3 -0.47" size="0.003 0.01 0.05" euler="0 -0.05 0"/>
      <geom name="guide_yp" class="hole" pos="0 0.334 -0.47" size="0.01 0.003 0.05" euler="-0.05 0 0"/>
      <geom name="guide_yn" class="hole" pos="0 0.266 -0.47" size="0.01 0.003 0.05" euler="0.05 0 0"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="a_shoulder_pan" joint="r_shoulder_pan_joint"/>
    <motor name="a_shoulder_lift" joint="r_shoulder_lift_joint"/>
    <motor name="a_upper_arm_roll" joint="r_upper_arm_roll_joint"/>
    <motor name="a_elbow_flex" joint="r_elbow_flex_joint"/>
    <motor name="a_forearm_roll" joint="r_forearm_roll_joint"/>
    <motor name="a_wrist_flex" joint="r_wrist_flex_joint"/>
    <motor name="a_wrist_roll" joint="r_wrist_roll_joint"/>
  </actuator>
</mujoco>
