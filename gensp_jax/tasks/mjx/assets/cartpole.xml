<!-- Cart on an unlimited rail with a uniform pole on a hinge (qpos = [x, theta], theta = 0
     upright). The pole's length and mass and the cart's mass are overridden per task by
     gensp_jax.tasks.mjx.cartpole. No contacts, no rail limits (the reward keeps the cart near 0). -->
<mujoco model="cartpole">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.01" integrator="Euler" gravity="0 0 -9.81">
    <flag constraint="disable" contact="disable" frictionloss="disable" limit="disable" equality="disable" sensor="disable" warmstart="disable"/>
  </option>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <body name="cart" pos="0 0 0">
      <joint name="slider" type="slide" axis="1 0 0" damping="0.1"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <geom name="cart" type="box" size="0.2 0.1 0.05"/>
      <body name="pole" pos="0 0 0">
        <joint name="hinge" type="hinge" axis="0 1 0" damping="0.01"/>
        <inertial pos="0 0 0.5" mass="0.1" diaginertia="0.0083333 0.0083333 0.00002"/>
        <geom name="pole" type="capsule" fromto="0 0 0 0 0 1" size="0.02"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor name="force" joint="slider" gear="10" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
