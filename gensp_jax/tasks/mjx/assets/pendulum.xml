<!-- A uniform rod on a hinge (gym's Pendulum-v1 geometry: I_pivot = m L^2 / 3). qpos = 0 is
     upright; the rod's mass, length (inertial frame) and the hinge damping are overridden per
     task by gensp_jax.tasks.mjx.pendulum. No contacts. -->
<mujoco model="pendulum">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.01" integrator="Euler" gravity="0 0 -9.81">
    <flag constraint="disable" contact="disable" frictionloss="disable" limit="disable" equality="disable" sensor="disable" warmstart="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="pole" pos="0 0 0">
      <joint name="hinge" type="hinge" axis="0 1 0" damping="0.05"/>
      <inertial pos="0 0 0.5" mass="1" diaginertia="0.083333 0.083333 0.0002"/>
      <geom name="rod" type="capsule" fromto="0 0 0 0 0 1" size="0.02"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="torque" joint="hinge" gear="2" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
