<!--
  clbench pendulum: one hinge, a point-mass-like bob, one torque motor.

  Written for clbench.  Angle convention: the hinge angle qpos[0] = theta is 0 when the bob
  stands straight up (+z) and pi when it hangs down; a positive torque accelerates theta.
  With the bob at r = l (sin theta, 0, cos theta), gravity gives the torque +m g l sin(theta),
  so  m l^2 theta_ddot = m g l sin(theta) - b theta_dot + u.

  The defaults below (1 kg at 1 m, no damping, +-3 Nm) are overwritten at load time from
  PendulumTask.Config through mujoco.MjSpec (bob mass / position / inertia, hinge damping,
  gravity, ctrlrange), so this file is only the template.
-->
<mujoco model="clbench_pendulum">
  <compiler angle="radian" inertiafromgeom="false" autolimits="true"/>
  <option timestep="0.01" gravity="0 0 -9.81" integrator="Euler">
    <flag contact="disable"/>
  </option>

  <visual>
    <global offwidth="640" offheight="480"/>
  </visual>

  <worldbody>
    <geom name="pivot" type="cylinder" fromto="0 -0.04 0 0 0.04 0" size="0.03"
          contype="0" conaffinity="0" rgba="0.3 0.3 0.3 1"/>
    <body name="pole" pos="0 0 0">
      <joint name="hinge" type="hinge" axis="0 1 0" pos="0 0 0" damping="0" armature="0"
             limited="false"/>
      <!-- all the mass sits in the bob: a point mass with a negligible own inertia -->
      <inertial pos="0 0 1" mass="1" diaginertia="1e-6 1e-6 1e-6"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 1" size="0.015"
            contype="0" conaffinity="0" rgba="0.6 0.6 0.6 1"/>
      <geom name="bob" type="sphere" pos="0 0 1" size="0.05"
            contype="0" conaffinity="0" rgba="0.8 0.2 0.2 1"/>
      <site name="tip" pos="0 0 1" size="0.01"/>
    </body>
  </worldbody>

  <actuator>
    <motor name="torque" joint="hinge" gear="1" ctrllimited="true" ctrlrange="-3 3"/>
  </actuator>
</mujoco>
