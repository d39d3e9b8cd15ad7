<!-- Language-grounded pick and place (the paper's "pick place" ALOHA task, a simulated proxy):
     two objects (a yellow "corn", a purple "eggplant") and two receptacles (a blue "bowl", a white
     "plate") on the table; the instruction names one object and one receptacle.
     The receptacles are mocap bodies, so reset can place them anywhere, and they are visual only
     (contype 0): an object "in" a receptacle rests on the table inside its footprint. This keeps the
     contact set to objects vs table and objects vs finger pads (MJX cost grows with contact pairs).
     userdata[0] / userdata[1] hold the named object / receptacle index, so the success rule can be
     evaluated from the physics data alone. -->
<mujoco model="aloha_pick_place">
  <include file="aloha_robot.xml"/>
  <size nuserdata="2"/>
  <worldbody>
    <body name="corn" pos="0.1 0.4 0.022">
      <freejoint name="corn_joint"/>
      <geom name="corn" type="box" size="0.018 0.018 0.022" mass="0.05" rgba="0.95 0.8 0.1 1"/>
    </body>
    <body name="eggplant" pos="0.1 0.6 0.02">
      <freejoint name="eggplant_joint"/>
      <geom name="eggplant" type="box" size="0.02 0.02 0.02" mass="0.05" rgba="0.45 0.15 0.6 1"/>
    </body>
    <body name="bowl" mocap="true" pos="0.2 0.4 0">
      <geom name="bowl_base" type="box" pos="0 0 0.001" size="0.05 0.05 0.001" rgba="0.15 0.35 0.85 1"/>
      <geom type="box" pos="0.05 0 0.012" size="0.004 0.054 0.012" rgba="0.15 0.35 0.85 1"/>
      <geom type="box" pos="-0.05 0 0.012" size="0.004 0.054 0.012" rgba="0.15 0.35 0.85 1"/>
      <geom type="box" pos="0 0.05 0.012" size="0.054 0.004 0.012" rgba="0.15 0.35 0.85 1"/>
      <geom type="box" pos="0 -0.05 0.012" size="0.054 0.004 0.012" rgba="0.15 0.35 0.85 1"/>
    </body>
    <body name="plate" mocap="true" pos="0.2 0.6 0">
      <geom name="plate_base" type="cylinder" pos="0 0 0.002" size="0.055 0.002" rgba="0.92 0.92 0.92 1"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="corn" geom2="table" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="eggplant" geom2="table" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="corn" geom2="left/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="corn" geom2="left/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="corn" geom2="right/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="corn" geom2="right/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="eggplant" geom2="left/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="eggplant" geom2="left/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="eggplant" geom2="right/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="eggplant" geom2="right/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
  </contact>
</mujoco>
