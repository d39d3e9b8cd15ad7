<!-- Franka "toasting" (Dasari et al. 2024, Sec. 5.4): pick up the bread slice, put it into the toaster
     slot, push the toaster's lever down. The toaster is built from boxes: two long walls, two end walls
     and a slot floor around a 4.4 x 12 cm slot whose long axis is world y; the lever is a knob on a
     vertical slide joint on the toaster's +y end, sprung up against its top stop. The toaster rides on
     two heavily damped slide joints (x, y), so reset can place it anywhere without changing the model. -->
<mujoco model="franka_toast">
  <include file="franka_robot.xml"/>
  <default>
    <default class="toaster">
      <geom type="box" rgba="0.75 0.76 0.8 1" friction="0.6 0.005 0.0001"/>
    </default>
  </default>
  <worldbody>
    <body name="toaster" pos="0.55 0.15 0">
      <joint name="toaster_x" type="slide" axis="1 0 0" range="-0.2 0.2" damping="3000" armature="5"/>
      <joint name="toaster_y" type="slide" axis="0 1 0" range="-0.2 0.2" damping="3000" armature="5"/>
      <inertial pos="0 0 0.05" mass="1.5" diaginertia="0.01 0.01 0.01"/>
      <geom name="wall_front" class="toaster" pos="-0.046 0 0.05" size="0.024 0.09 0.05"/>
      <geom name="wall_back" class="toaster" pos="0.046 0 0.05" size="0.024 0.09 0.05"/>
      <geom name="wall_left" class="toaster" pos="0 -0.075 0.05" size="0.022 0.015 0.05"/>
      <geom name="wall_right" class="toaster" pos="0 0.075 0.05" size="0.022 0.015 0.05"/>
      <geom name="slot_floor" class="toaster" pos="0 0 0.02" size="0.022 0.06 0.02" rgba="0.3 0.1 0.05 1"/>
      <geom name="lever_guide" type="box" pos="0 0.0915 0.06" size="0.006 0.0015 0.035" rgba="0.15 0.15 0.15 1"/>
      <body name="lever" pos="0 0.105 0.09">
        <!-- Sprung up (springref above the top stop) so gravity cannot sag it; 4 N pushes it fully down. -->
        <joint name="lever" type="slide" axis="0 0 1" range="-0.05 0" stiffness="60" springref="0.02"
               damping="2" armature="0.01"/>
        <geom name="lever" type="box" size="0.015 0.015 0.008" mass="0.03" rgba="0.1 0.1 0.1 1"/>
      </body>
    </body>
    <body name="bread" pos="0.5 -0.15 0.045">
      <freejoint name="bread"/>
      <geom name="bread" type="box" size="0.012 0.045 0.045" mass="0.05" rgba="0.85 0.65 0.35 1"
            friction="1 0.005 0.0001"/>
    </body>
  </worldbody>
  <!-- Every contact in the scene. Finger pads grip with torsional friction (condim 4) so an off-centre
       grasp does not let the slice swing about the finger axis. -->
  <contact>
    <pair geom1="bread" geom2="table"/>
    <pair geom1="bread" geom2="left_pad" condim="4" friction="1.5 1.5 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="bread" geom2="right_pad" condim="4" friction="1.5 1.5 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="bread" geom2="slot_floor"/>
    <pair geom1="bread" geom2="wall_front" friction="0.4 0.4 0.005 0.0001 0.0001"/>
    <pair geom1="bread" geom2="wall_back" friction="0.4 0.4 0.005 0.0001 0.0001"/>
    <pair geom1="bread" geom2="wall_left" friction="0.4 0.4 0.005 0.0001 0.0001"/>
    <pair geom1="bread" geom2="wall_right" friction="0.4 0.4 0.005 0.0001 0.0001"/>
    <pair geom1="lever" geom2="left_pad"/>
    <pair geom1="lever" geom2="right_pad"/>
    <pair geom1="left_pad" geom2="table"/>
    <pair geom1="right_pad" geom2="table"/>
  </contact>
</mujoco>
