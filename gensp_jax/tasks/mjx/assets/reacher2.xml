<!-- Planar 2-link reacher (hinges about z, no gravity). Link lengths (child body and tip
     positions, inertial frames) and masses are overridden per task by
     gensp_jax.tasks.mjx.reacher; the target is task data, not part of the model. -->
<mujoco model="reacher2">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.01" integrator="Euler" gravity="0 0 0">
    <flag constraint="disable" contact="disable" frictionloss="disable" limit="disable" equality="disable" sensor="disable" warmstart="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0"/>
    <joint type="hinge" axis="0 0 1" damping="0.5" armature="0.01"/>
  </default>
  <worldbody>
    <body name="link0" pos="0 0 0">
      <joint name="j0"/>
      <inertial pos="0.4 0 0" mass="1" diaginertia="0.0002 0.053333 0.053333"/>
      <geom type="capsule" fromto="0 0 0 0.8 0 0" size="0.02"/>
      <body name="link1" pos="0.8 0 0">
        <joint name="j1"/>
        <inertial pos="0.4 0 0" mass="1" diaginertia="0.0002 0.053333 0.053333"/>
        <geom type="capsule" fromto="0 0 0 0.8 0 0" size="0.02"/>
        <site name="tip" pos="0.8 0 0" size="0.02"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="m0" joint="j0" gear="1" ctrllimited="true" ctrlrange="-1 1"/>
    <motor name="m1" joint="j1" gear="1" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
