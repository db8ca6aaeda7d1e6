<!--
  clbench door opening: a 6-motor PR2-like arm with an L-shaped hook and a hinged door with a
  bar handle.  Written for clbench from the facts in the GPS notes (arm family, 6 motors,
  hook = finger plus downward tip, door on a z hinge with range [-2, 0] and damping 5) and the
  redesigned door of the feasibility study (light door, handle bar on posts with a clear gap
  for the hook tip, target sites through the bar, friction on hook and bar).

  Frames: world z up; the arm base stands at (0.45, -0.45, 0.55) yawed 1.2 rad toward the
  door, whose closed face is at y ~ 0.58 (door centre (0.35, 0.6, 0.3), yawed 0.2 rad).
  Negative hinge angles swing the free end of the door toward the robot (opening = pulling).
  The body `base` is the arm base that the task conditions offset (body_pos += (x, y, 0)).

  Collision bits: arm geoms that may touch the door (forearm, wrist, palm, hook) have
  contype 2 / conaffinity 1; door geoms contype 1 / conaffinity 2; everything else 0 / 0.
  So the arm never collides with itself and the door only with those arm geoms.
-->
<mujoco model="clbench_door">
  <compiler angle="radian" inertiafromgeom="true" autolimits="true"/>
  <option timestep="0.01" gravity="0 0 0" integrator="Euler" iterations="20"/>

  <default>
    <joint armature="0.04" damping="1" limited="true"/>
    <geom contype="0" conaffinity="0" condim="1" friction="0.5 0.1 0.1" density="1000"
          rgba="0.7 0.7 0.7 1"/>
    <motor ctrllimited="true" ctrlrange="-100 100" gear="1"/>
    <default class="arm_contact">
      <geom contype="2" conaffinity="1"/>
    </default>
    <default class="hook">
      <geom contype="2" conaffinity="1" condim="3" friction="1 0.005 0.0001" rgba="0.9 0.4 0.1 1"/>
    </default>
    <default class="door">
      <geom contype="1" conaffinity="2" rgba="0.55 0.4 0.25 1"/>
    </default>
    <default class="handle">
      <geom contype="1" conaffinity="2" condim="3" friction="1 0.005 0.0001" rgba="0.8 0.8 0.2 1"/>
    </default>
  </default>

  <worldbody>
    <!-- arm base, offset by the conditions.  Moved from the GPS (0.35, -0.35, 0.5) and yawed
         1.2 rad so that the hooked pose behind the bar is reachable with margin on every joint
         (the shoulder pan stays below its 1.71 limit) for door angles 0 to -1.3 at all four
         training offsets, while the start pose keeps the hook 0.1-0.3 m in front of the door
         (facing the door squarely, the start pose would reach through it) -->
    <body name="base" pos="0.45 -0.45 0.55" quat="0.82533561 0 0 0.56464247">
      <body name="shoulder_pan_link" pos="0 0 0">
        <joint name="shoulder_pan" type="hinge" axis="0 0 1" range="-2.2854 1.7146" damping="1"/>
        <geom name="shoulder" type="capsule" fromto="0 0 -0.35 0 0 0.15" size="0.1"/>
        <body name="shoulder_lift_link" pos="0.1 0 0">
          <joint name="shoulder_lift" type="hinge" axis="0 1 0" range="-0.5236 1.3963" damping="10"/>
          <geom name="shoulder_lift" type="capsule" fromto="0 -0.08 0 0 0.08 0" size="0.07"/>
          <body name="upper_arm_link" pos="0 0 0">
            <joint name="upper_arm_roll" type="hinge" axis="1 0 0" range="-3.9 0.8" damping="0.1"/>
            <geom name="upper_arm" type="capsule" fromto="0 0 0 0.4 0 0" size="0.06"/>
            <body name="forearm_link" pos="0.4 0 0">
              <joint name="elbow_flex" type="hinge" axis="0 1 0" range="-2.3213 0" damping="1"/>
              <geom name="elbow" type="capsule" fromto="0 -0.05 0 0 0.05 0" size="0.05"/>
              <geom name="forearm" class="arm_contact" type="capsule" fromto="0.06 0 0 0.321 0 0"
                    size="0.045"/>
              <body name="wrist_flex_link" pos="0.321 0 0">
                <joint name="wrist_flex" type="hinge" axis="0 1 0" range="-2.094 0" damping="0.1"/>
                <geom name="wrist" class="arm_contact" type="sphere" size="0.035"/>
                <body name="wrist_roll_link" pos="0 0 0">
                  <joint name="wrist_roll" type="hinge" axis="1 0 0" range="-0.04 0.04" damping="10"/>
                  <geom name="palm" class="arm_contact" type="box" pos="0.06 0 0" size="0.05 0.03 0.02"/>
                  <!-- L-shaped hook: finger 0.15 along its mount's x axis, tip 0.15 straight down
                       from the finger's end.  The mount pitches the hook 0.9 rad down: the PR2 wrist
                       flex only bends up ([-2.094, 0]), and with the hook level the tip could not
                       hang vertically behind the bar; pitched, it can for door angles 0 to -1.3 -->
                  <body name="hook" pos="0.1 0 0" euler="0 0.9 0">
                    <geom name="finger" class="hook" type="capsule" fromto="0 0 0 0.15 0 0" size="0.015"/>
                    <geom name="tip" class="hook" type="capsule" fromto="0.15 0 0 0.15 0 -0.15" size="0.015"/>
                    <site name="link_top" pos="0.15 0 0" size="0.01"/>
                    <site name="link_bottom" pos="0.15 0 -0.15" size="0.01"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- door: 1.0 x 0.04 x 1.2 box of density 100 (4.8 kg), hinge at its left edge -->
    <body name="door" pos="0.35 0.6 0.3" euler="0 0 0.2">
      <joint name="door_hinge" type="hinge" pos="-0.5 0 0" axis="0 0 1" range="-2 0" damping="5"
             armature="0"/>
      <geom name="door_panel" class="door" type="box" size="0.5 0.02 0.6" density="100"/>
      <!-- handle 0.40 m from the hinge: bar of radius 0.015 with a 0.10 m clear gap to the door
           face, held by two box posts; the gap between the posts (0.18 m) takes the hook tip -->
      <geom name="handle_bar" class="handle" type="capsule" fromto="-0.21 -0.135 0.15 0.01 -0.135 0.15"
            size="0.015" density="100"/>
      <geom name="handle_post_a" class="handle" type="box" pos="-0.2 -0.0775 0.15"
            size="0.01 0.0575 0.015" density="100"/>
      <geom name="handle_post_b" class="handle" type="box" pos="0.0 -0.0775 0.15"
            size="0.01 0.0575 0.015" density="100"/>
      <!-- cost targets.  above_handle: in the gap, 0.05 above the bar axis (hook bend, and the
           tip end during the approach).  handle: 0.10 below the bar axis and 0.03 past it on the
           robot side, 0.06 "through" the bar: a tip hanging behind the bar can approach it only
           by pressing the bar, so reaching for it pulls the door.  handle_gap (not observed):
           0.075 behind handle, in the gap; the lower target of the contact-free reach stage -->
      <site name="above_handle" pos="-0.1 -0.07 0.2" size="0.01"/>
      <site name="handle" pos="-0.1 -0.165 0.05" size="0.01"/>
      <site name="handle_gap" pos="-0.1 -0.09 0.05" size="0.01"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="shoulder_pan" joint="shoulder_pan"/>
    <motor name="shoulder_lift" joint="shoulder_lift"/>
    <motor name="upper_arm_roll" joint="upper_arm_roll"/>
    <motor name="elbow_flex" joint="elbow_flex"/>
    <motor name="wrist_flex" joint="wrist_flex"/>
    <motor name="wrist_roll" joint="wrist_roll"/>
  </actuator>
</mujoco>
