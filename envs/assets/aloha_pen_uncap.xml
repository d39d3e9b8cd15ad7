<!-- Pen uncap (the paper's ALOHA "pen uncap", a simulated proxy): a marker-sized pen lies on the
     table along x with its cap towards the left arm. The cap rides a slide joint along the pen's
     axis whose dry friction (frictionloss, 1 N) is the detent: gravity and brushes leave it on,
     a gripper pulling it off overcomes it. The friction constraint is made nearly hard
     (solimpfriction 0.99-0.999; the default 0.9-0.95 lets a 0.5 N pull creep the cap 2 cm in 0.5 s).
     The joint range ends 8 cm out, where the cap has cleared the nib by 5 cm. Contacts: pen parts vs table, barrel vs the right pads, cap vs the left pads. -->
<mujoco model="aloha_pen_uncap">
  <include file="aloha_robot.xml"/>
  <worldbody>
    <body name="pen" pos="0.1 0.5 0.013">
      <freejoint name="pen_joint"/>
      <geom name="barrel" type="box" size="0.05 0.011 0.013" mass="0.03" rgba="0.1 0.55 0.25 1"/>
      <geom name="nib" type="box" pos="-0.056 0 0" size="0.006 0.004 0.004" mass="0.001" rgba="0.9 0.9 0.9 1"/>
      <body name="cap" pos="-0.06 0 0">
        <joint name="cap_slide" type="slide" axis="-1 0 0" range="0 0.08" frictionloss="1.0" damping="0.2"
               solimpfriction="0.99 0.999 0.001"/>
        <geom name="cap" type="box" size="0.022 0.014 0.013" mass="0.01" rgba="0.9 0.45 0.05 1"/>
      </body>
    </body>
  </worldbody>
  <contact>
    <pair geom1="barrel" geom2="table" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="cap" geom2="table" friction="1 1 0.005 0.0001 0.0001"/>
    <pair geom1="barrel" geom2="right/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="barrel" geom2="right/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="cap" geom2="left/left_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
    <pair geom1="cap" geom2="left/right_pad" condim="4" friction="1 1 0.01 0.0001 0.0001" solref="0.01 1"/>
  </contact>
</mujoco>
