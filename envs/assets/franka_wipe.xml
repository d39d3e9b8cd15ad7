<!-- Franka "wiping" (Dasari et al. 2024, Sec. 5.4): grasp the sponge and push the debris (three small
     cubes) into the dustpan. The dustpan is a flat 10 x 14 cm region on the table with a back wall
     that stops the debris; it rides on two heavily damped slide joints (x, y) so reset can place it. -->
<mujoco model="franka_wipe">
  <include file="franka_robot.xml"/>
  <default>
    <default class="debris">
      <geom type="box" size="0.008 0.008 0.008" mass="0.01" rgba="0.35 0.25 0.2 1" friction="0.5 0.005 0.0001"/>
    </default>
  </default>
  <worldbody>
    <body name="dustpan" pos="0.66 0 0">
      <joint name="dustpan_x" type="slide" axis="1 0 0" range="-0.2 0.2" damping="3000" armature="5"/>
      <joint name="dustpan_y" type="slide" axis="0 1 0" range="-0.3 0.3" damping="3000" armature="5"/>
      <inertial pos="0 0 0.01" mass="0.5" diaginertia="0.01 0.01 0.01"/>
      <geom name="dustpan_floor" type="box" pos="0 0 0.0005" size="0.05 0.07 0.0005" rgba="0.15 0.35 0.75 1"/>
      <geom name="dustpan_wall" type="box" pos="0.055 0 0.015" size="0.005 0.075 0.015" rgba="0.15 0.35 0.75 1"/>
      <geom name="dustpan_side_l" type="box" pos="0 -0.0725 0.006" size="0.05 0.0025 0.006" rgba="0.15 0.35 0.75 1"/>
      <geom name="dustpan_side_r" type="box" pos="0 0.0725 0.006" size="0.05 0.0025 0.006" rgba="0.15 0.35 0.75 1"/>
    </body>
    <body name="sponge" pos="0.45 -0.22 0.02">
      <freejoint name="sponge"/>
      <geom name="sponge" type="box" size="0.02 0.045 0.02" mass="0.04" rgba="0.95 0.85 0.2 1"
            friction="0.6 0.005 0.0001"/>
    </body>
    <body name="debris_0" pos="0.48 0.0 0.008">
      <freejoint name="debris_0"/>
      <geom name="debris_0" class="debris"/>
    </body>
    <body name="debris_1" pos="0.5 0.02 0.008">
      <freejoint name="debris_1"/>
      <geom name="debris_1" class="debris"/>
    </body>
    <body name="debris_2" pos="0.52 -0.02 0.008">
      <freejoint name="debris_2"/>
      <geom name="debris_2" class="debris"/>
    </body>
  </worldbody>
  <!-- Every contact in the scene: the dustpan's low side rails are visual only. -->
  <contact>
    <pair geom1="sponge" geom2="table" friction="0.5 0.5 0.005 0.0001 0.0001"/>
    <pair geom1="sponge" geom2="left_pad" condim="4" friction="1.5 1.5 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="sponge" geom2="right_pad" condim="4" friction="1.5 1.5 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="sponge" geom2="dustpan_wall"/>
    <pair geom1="debris_0" geom2="table"/>
    <pair geom1="debris_1" geom2="table"/>
    <pair geom1="debris_2" geom2="table"/>
    <pair geom1="debris_0" geom2="sponge"/>
    <pair geom1="debris_1" geom2="sponge"/>
    <pair geom1="debris_2" geom2="sponge"/>
    <pair geom1="debris_0" geom2="dustpan_wall"/>
    <pair geom1="debris_1" geom2="dustpan_wall"/>
    <pair geom1="debris_2" geom2="dustpan_wall"/>
    <pair geom1="debris_0" geom2="debris_1"/>
    <pair geom1="debris_0" geom2="debris_2"/>
    <pair geom1="debris_1" geom2="debris_2"/>
    <pair geom1="left_pad" geom2="table"/>
    <pair geom1="right_pad" geom2="table"/>
  </contact>
</mujoco>
