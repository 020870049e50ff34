<mujoco model="point_mass">
  <!-- A force-actuated point mass on a horizontal plane (paper Sec. III-A). Gravity points along -z,
       orthogonal to both slide joints, so it has no effect and the dynamics are exactly linear:
       m * dv/dt = gear * u - damping * v. -->
  <compiler angle="radian"/>
  <option timestep="0.01" integrator="RK4"/>
  <default>
    <geom contype="0" conaffinity="0"/>
  </default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" pos="0 0 0" size="2 2 0.1" rgba="0.9 0.9 0.9 1"/>
    <!-- Mocap body: world-body sites are static in MuJoCo and would not follow a new target. -->
    <body name="target" mocap="true" pos="0 0 0.01">
      <site name="target" pos="0 0 0" size="0.04" rgba="1 0.1 0.1 0.6"/>
    </body>
    <body name="mass" pos="0 0 0.05">
      <inertial pos="0 0 0" mass="0.5" diaginertia="0.0005 0.0005 0.0005"/>
      <joint name="slide_x" type="slide" axis="1 0 0" damping="0.5"/>
      <joint name="slide_y" type="slide" axis="0 1 0" damping="0.5"/>
      <geom name="ball" type="sphere" size="0.05" rgba="0.2 0.4 0.9 1"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="force_x" joint="slide_x" gear="1" ctrllimited="true" ctrlrange="-1 1"/>
    <motor name="force_y" joint="slide_y" gear="1" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
