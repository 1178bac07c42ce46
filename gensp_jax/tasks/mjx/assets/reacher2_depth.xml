<!-- Planar 2-link reacher seen by a depth camera (gensp_jax.tasks.mjx.reacher_depth): reacher2.xml
     plus a ground plane at z = 0, the link capsules lying on it (axis at z = 0.08, radius 0.08),
     a target sphere on two slide joints and a camera straight above the base. Link lengths
     (child body, tip site, inertial frames AND the capsules' position and half-length) and
     masses are overridden per task; the target is drawn per episode into qpos[2:4] (target_x,
     target_y). Gravity 0 and contacts off: the target joints feel no force and stay put.
     Camera: 2.5 m above the base, vertical field of view 90 deg: it sees 2.5 m either side of
     the base at the ground, 2.34 m at the links' tops and 2.1 m at the sphere's centre (0.4 m
     up, radius 0.2 m, above the arm): the whole reachable disc (2 m for links of at most 1 m)
     and every target centred within 1.9 m (target_radius <= 0.95) are wholly in view.
     A 16x16 image has a pixel pitch of 0.26 m at the sphere's height: a sphere of radius
     0.2 m > pitch / sqrt(2) always covers a pixel centre. Links (0.16 m wide, pitch 0.29 m at
     their tops) are seen at some pixel centres along them at 16x16, along all of them from
     about 32x32 (rays go through pixel centres: no anti-aliasing). depth_far: the depth
     image's far distance (m), beyond the ground's planar depth of 2.5 m. -->
<mujoco model="reacher2_depth">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.01" integrator="Euler" gravity="0 0 0">
    <flag constraint="disable" contact="disable" frictionloss="disable" limit="disable" equality="disable" sensor="disable" warmstart="disable"/>
  </option>
  <custom>
    <numeric name="depth_far" data="3.0"/>
  </custom>
  <default>
    <geom contype="0" conaffinity="0"/>
    <joint type="hinge" axis="0 0 1" damping="0.5" armature="0.01"/>
  </default>
  <worldbody>
    <geom name="ground" type="plane" pos="0 0 0" size="0 0 0.1"/>
    <camera name="depth" pos="0 0 2.5" xyaxes="1 0 0 0 1 0" fovy="90"/>
    <body name="link0" pos="0 0 0">
      <joint name="j0"/>
      <inertial pos="0.4 0 0" mass="1" diaginertia="0.0002 0.053333 0.053333"/>
      <geom name="link0" type="capsule" fromto="0 0 0.08 0.8 0 0.08" size="0.08"/>
      <body name="link1" pos="0.8 0 0">
        <joint name="j1"/>
        <inertial pos="0.4 0 0" mass="1" diaginertia="0.0002 0.053333 0.053333"/>
        <geom name="link1" type="capsule" fromto="0 0 0.08 0.8 0 0.08" size="0.08"/>
        <site name="tip" pos="0.8 0 0" size="0.02"/>
      </body>
    </body>
    <body name="target" pos="0 0 0.4">
      <joint name="target_x" type="slide" axis="1 0 0" damping="0" armature="0"/>
      <joint name="target_y" type="slide" axis="0 1 0" damping="0" armature="0"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.016 0.016 0.016"/>
      <geom name="target" type="sphere" size="0.2"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="m0" joint="j0" gear="1" ctrllimited="true" ctrlrange="-1 1"/>
    <motor name="m1" joint="j1" gear="1" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
