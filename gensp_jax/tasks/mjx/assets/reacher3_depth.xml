<!-- Planar 3-link reacher seen by a depth camera (gensp_jax.tasks.mjx.reacher_depth): reacher3.xml
     plus a ground plane at z = 0, the link capsules lying on it (axis at z = 0.08, radius 0.08),
     a target sphere on two slide joints and a camera straight above the base. Link lengths
     (child bodies, tip site, inertial frames AND the capsules' position and half-length) and
     masses are overridden per task; the target is drawn per episode into qpos[3:5] (target_x,
     target_y). Gravity 0 and contacts off: the target joints feel no force and stay put.
     The camera and target are reacher2_depth.xml's scaled by 3/2 (reach 3 m instead of 2 m):
     camera 3.75 m above the base, vertical field of view 90 deg (3.75 m either side at the
     ground, 3.59 m at the links' tops, 3.15 m at the sphere's centre, 0.6 m up, radius 0.3 m).
     A 16x16 image: pixel pitch 0.39 m at the sphere's height < 0.3 m x sqrt(2), so the sphere
     always covers a pixel centre. depth_far: the depth image's far distance (m). -->
<mujoco model="reacher3_depth">
  <compiler angle="radian" inertiafromgeom="false"/>
  <option timestep="0.01" integrator="Euler" gravity="0 0 0">
    <flag constraint="disable" contact="disable" frictionloss="disable" limit="disable" equality="disable" sensor="disable" warmstart="disable"/>
  </option>
  <custom>
    <numeric name="depth_far" data="4.5"/>
  </custom>
  <default>
    <geom contype="0" conaffinity="0"/>
    <joint type="hinge" axis="0 0 1" damping="0.5" armature="0.01"/>
  </default>
  <worldbody>
    <geom name="ground" type="plane" pos="0 0 0" size="0 0 0.1"/>
    <camera name="depth" pos="0 0 3.75" xyaxes="1 0 0 0 1 0" fovy="90"/>
    <body name="link0" pos="0 0 0">
      <joint name="j0"/>
      <inertial pos="0.275 0 0" mass="1" diaginertia="0.0002 0.025208 0.025208"/>
      <geom name="link0" type="capsule" fromto="0 0 0.08 0.55 0 0.08" size="0.08"/>
      <body name="link1" pos="0.55 0 0">
        <joint name="j1"/>
        <inertial pos="0.275 0 0" mass="1" diaginertia="0.0002 0.025208 0.025208"/>
        <geom name="link1" type="capsule" fromto="0 0 0.08 0.55 0 0.08" size="0.08"/>
        <body name="link2" pos="0.55 0 0">
          <joint name="j2"/>
          <inertial pos="0.275 0 0" mass="1" diaginertia="0.0002 0.025208 0.025208"/>
          <geom name="link2" type="capsule" fromto="0 0 0.08 0.55 0 0.08" size="0.08"/>
          <site name="tip" pos="0.55 0 0" size="0.02"/>
        </body>
      </body>
    </body>
    <body name="target" pos="0 0 0.6">
      <joint name="target_x" type="slide" axis="1 0 0" damping="0" armature="0"/>
      <joint name="target_y" type="slide" axis="0 1 0" damping="0" armature="0"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.036 0.036 0.036"/>
      <geom name="target" type="sphere" size="0.3"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="m0" joint="j0" gear="1" ctrllimited="true" ctrlrange="-1 1"/>
    <motor name="m1" joint="j1" gear="1" ctrllimited="true" ctrlrange="-1 1"/>
    <motor name="m2" joint="j2" gear="1" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
