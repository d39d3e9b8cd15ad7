<!-- ACT "transfer cube": the right arm picks a 4 cm red cube and hands it to the left arm. -->
<mujoco model="aloha_transfer_cube">
  <include file="aloha_robot.xml"/>
  <worldbody>
    <body name="box" pos="0.1 0.5 0.02">
      <freejoint name="red_box_joint"/>
      <geom name="red_box" type="box" size="0.02 0.02 0.02" mass="0.05" rgba="0.9 0.1 0.1 1"/>
    </body>
  </worldbody>
  <!-- The only contacts in the scene: cube vs the four finger pads and vs the table. -->
  <contact>
    <pair geom1="red_box" geom2="table" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="red_box" geom2="left/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="red_box" geom2="left/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="red_box" geom2="right/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="red_box" geom2="right/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
  </contact>
</mujoco>
