<!-- Sushi cut (the paper's long-horizon ALOHA task, a geometric proxy: nothing deforms or splits).
     A maki roll (a capsule lying along its axis, three red rings marking where to cut it into four) starts
     on the table in front of a cutting board; a knife (a box handle above a thin box blade, a cleaver held
     upright) hangs by its handle on the rim of a slot-shaped cup behind the board, its blade inside.
     The board and the cup are mocap bodies, so reset can move them (and turn the cup).
     The blade has no contact with the roll: a cut is scored geometrically (envs/tasks/sushi_cut.py), and
     the blade passes through the roll down to the board, which stops it. The knife's centre of mass lies
     in the blade, below the rim it hangs from, so it hangs still in the cup.
     Contacts (17 pairs): roll vs table and board, with rolling friction (condim 6: a rigid capsule set
     down with the slightest spin would otherwise roll off the board); handle vs the cup's two long walls
     (the rim it hangs from); blade vs those walls and the board; handle and blade vs table (a dropped
     knife); handle and roll vs all four finger pads (condim 4). -->
<mujoco model="aloha_sushi_cut">
  <include file="aloha_robot.xml"/>
  <!-- userdata: cut latches of the three marks, the marks' "blade came from above" flags, the arm that
       first took the knife out of the cup (0 none, 1 left, 2 right), and the re-grasp latch. -->
  <size nuserdata="8"/>
  <worldbody>
    <body name="board" mocap="true" pos="0 0.5 0">
      <geom name="board" type="box" pos="0 0 0.006" size="0.11 0.055 0.006" rgba="0.85 0.7 0.45 1"/>
    </body>
    <body name="cup" mocap="true" pos="0 0.66 0">
      <geom name="cup_wall_px" type="box" pos="0.012 0 0.031" size="0.006 0.048 0.031" rgba="0.92 0.92 0.95 1"/>
      <geom name="cup_wall_nx" type="box" pos="-0.012 0 0.031" size="0.006 0.048 0.031" rgba="0.92 0.92 0.95 1"/>
      <geom name="cup_end_py" type="box" pos="0 0.044 0.031" size="0.006 0.004 0.031" rgba="0.92 0.92 0.95 1"/>
      <geom name="cup_end_ny" type="box" pos="0 -0.044 0.031" size="0.006 0.004 0.031" rgba="0.92 0.92 0.95 1"/>
      <geom name="cup_floor" type="box" pos="0 0 0.002" size="0.006 0.04 0.002" rgba="0.92 0.92 0.95 1"/>
    </body>
    <body name="knife" pos="0 0.66 0.112">
      <freejoint name="knife_joint"/>
      <geom name="knife_handle" type="box" size="0.011 0.011 0.05" mass="0.03" rgba="0.35 0.2 0.1 1"/>
      <geom name="knife_blade" type="box" pos="0 0 -0.075" size="0.0015 0.035 0.025" mass="0.08"
            rgba="0.78 0.8 0.84 1"/>
    </body>
    <body name="roll" pos="0 0.34 0.018">
      <freejoint name="roll_joint"/>
      <geom name="roll" type="capsule" fromto="-0.065 0 0 0.065 0 0" size="0.018" mass="0.06"
            rgba="0.1 0.22 0.12 1"/>
      <geom name="mark_0" type="cylinder" fromto="-0.0408 0 0 -0.0392 0 0" size="0.0188" density="0"
            rgba="0.9 0.3 0.25 1"/>
      <geom name="mark_1" type="cylinder" fromto="-0.0008 0 0 0.0008 0 0" size="0.0188" density="0"
            rgba="0.9 0.3 0.25 1"/>
      <geom name="mark_2" type="cylinder" fromto="0.0392 0 0 0.0408 0 0" size="0.0188" density="0"
            rgba="0.9 0.3 0.25 1"/>
    </body>
  </worldbody>
  <contact>
    <pair geom1="roll" geom2="table" condim="6" friction="1 1 0.005 0.005 0.005"/>
    <pair geom1="roll" geom2="board" condim="6" friction="1 1 0.005 0.005 0.005"/>
    <pair geom1="knife_handle" geom2="cup_wall_px" friction="0.6 0.6 0.005 0.0001 0.0001"/>
    <pair geom1="knife_handle" geom2="cup_wall_nx" friction="0.6 0.6 0.005 0.0001 0.0001"/>
    <pair geom1="knife_blade" geom2="cup_wall_px" friction="0.3 0.3 0.005 0.0001 0.0001"/>
    <pair geom1="knife_blade" geom2="cup_wall_nx" friction="0.3 0.3 0.005 0.0001 0.0001"/>
    <pair geom1="knife_blade" geom2="board" friction="0.5 0.5 0.005 0.0001 0.0001"/>
    <pair geom1="knife_blade" geom2="table" friction="0.5 0.5 0.005 0.0001 0.0001"/>
    <pair geom1="knife_handle" geom2="table" friction="0.5 0.5 0.005 0.0001 0.0001"/>
    <pair geom1="knife_handle" geom2="left/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="knife_handle" geom2="left/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="knife_handle" geom2="right/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="knife_handle" geom2="right/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="roll" geom2="left/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="roll" geom2="left/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="roll" geom2="right/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="roll" geom2="right/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
  </contact>
</mujoco>
