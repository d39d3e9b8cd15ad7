<!-- ACT "insertion": the left arm picks the blue socket, the right arm the red peg, and the peg is
     pushed into the socket until it touches the pin. The socket is ACT's hollow square tube of four
     2 mm plates (inner half-width 18 mm) around a 8 cm pin, half-length 6 cm along x. -->
<mujoco model="aloha_insertion">
  <include file="aloha_robot.xml"/>
  <worldbody>
    <body name="peg" pos="0.15 0.5 0.01">
      <freejoint name="red_peg_joint"/>
      <geom name="red_peg" type="box" size="0.06 0.01 0.01" mass="0.05" rgba="0.9 0.1 0.1 1"/>
    </body>
    <body name="socket" pos="-0.15 0.5 0.022">
      <freejoint name="blue_socket_joint"/>
      <geom name="socket-1" type="box" pos="0 0 -0.02" size="0.06 0.018 0.002" mass="0.012" rgba="0.1 0.2 0.9 1"/>
      <geom name="socket-2" type="box" pos="0 0 0.02" size="0.06 0.018 0.002" mass="0.012" rgba="0.1 0.2 0.9 1"/>
      <geom name="socket-3" type="box" pos="0 0.02 0" size="0.06 0.002 0.018" mass="0.012" rgba="0.1 0.2 0.9 1"/>
      <geom name="socket-4" type="box" pos="0 -0.02 0" size="0.06 0.002 0.018" mass="0.012" rgba="0.1 0.2 0.9 1"/>
      <geom name="pin" type="box" pos="0 0 0" size="0.04 0.01 0.01" mass="0.002" rgba="0.9 0.1 0.1 1"/>
    </body>
  </worldbody>
  <!-- Contacts only where the task needs them: peg vs right pads, socket side walls vs left pads,
       peg vs the socket's five boxes, and both objects' undersides vs the table. -->
  <contact>
    <pair geom1="red_peg" geom2="table" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="socket-1" geom2="table" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="red_peg" geom2="right/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="red_peg" geom2="right/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="socket-3" geom2="left/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="socket-4" geom2="left/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="socket-3" geom2="left/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="socket-4" geom2="left/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="red_peg" geom2="socket-1" friction="0.3 0.3 0.005 0.0001 0.0001"/>
    <pair geom1="red_peg" geom2="socket-2" friction="0.3 0.3 0.005 0.0001 0.0001"/>
    <pair geom1="red_peg" geom2="socket-3" friction="0.3 0.3 0.005 0.0001 0.0001"/>
    <pair geom1="red_peg" geom2="socket-4" friction="0.3 0.3 0.005 0.0001 0.0001"/>
    <pair geom1="red_peg" geom2="pin" friction="0.3 0.3 0.005 0.0001 0.0001"/>
  </contact>
</mujoco>
