<!-- A Panda-like 7-DoF arm (Franka Emika Panda / FR3 kinematics) with a parallel gripper, built from
     primitives for MJX. Link offsets follow the published Panda DH parameters (d1=0.333, d3=0.316,
     a3=0.0825, a4=-0.0825, d5=0.384, a6=0.088, flange 0.107, hand rotated -45 deg about the flange z) and
     the Panda joint limits, as in mujoco_menagerie's franka_emika_panda; inertias are coarse, rounded
     values (every arm body is gravity-compensated, as Franka's controller does, so they matter little).
     World frame: table top is the plane z=0, the arm base sits at the origin, the arm faces +x.
     Nothing here collides by default (contype=conaffinity=0): the task files declare the few contact
     <pair>s they need (finger pads, hand, task objects, table), which keeps MJX's collision cost small. -->
<mujoco model="franka_robot">
  <compiler angle="radian" autolimits="true"/>
  <!-- 10 physics steps of 5 ms per 50 ms (20 Hz) control step. implicitfast integrates the servo and
       joint damping implicitly, so the stiff position servos are stable at this step; Newton converges
       in a few iterations on this small system and a short line search keeps MJX's while-loops cheap. -->
  <option timestep="0.005" integrator="implicitfast" solver="Newton" iterations="6" ls_iterations="6"
          cone="pyramidal" tolerance="1e-6"/>
  <size memory="1M"/>
  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0" condim="3" rgba="0.92 0.93 0.93 1"/>
    <joint limited="true" armature="0.1" damping="1" axis="0 0 1" range="-2.8973 2.8973"/>
    <!-- Joint-position servos: menagerie's stiffness, lighter velocity gains (damping ratio ~0.6 with the
         armature) and torque limits of 87 Nm (joints 1-4) and 30 Nm (5-7; the Panda's are 12): a PD servo
         must spend kv * speed of torque to move at all, and with menagerie's kv the wrist could not turn
         faster than 0.06 rad/s within 12 Nm. -->
    <general dyntype="none" biastype="affine" forcerange="-87 87"/>
    <default class="dark">
      <geom rgba="0.25 0.25 0.25 1"/>
    </default>
    <default class="finger">
      <joint type="slide" axis="0 1 0" range="0 0.04" armature="0.01" damping="5"/>
      <general gainprm="500" biasprm="0 -500 -10" forcerange="-30 30" ctrlrange="0 0.04"/>
    </default>
    <default class="pad">
      <geom type="box" size="0.009 0.004 0.012" pos="0 0.0055 0.045" rgba="0.2 0.2 0.2 1"
            friction="1.5 0.005 0.0001" solref="0.01 1"/>
    </default>
  </default>

  <worldbody>
    <light name="top_light" pos="0.4 0 1.6" dir="0 0 -1" diffuse="0.7 0.7 0.7" directional="true"/>
    <geom name="table" type="plane" size="1.0 0.8 0.01" pos="0.4 0 0" rgba="0.55 0.47 0.38 1"
          friction="1 0.005 0.0001"/>
    <!-- External camera (the paper's Franka setup uses a single one), in front of the robot to its
         right, looking at the workspace centre (0.5, 0.02, 0.05). xyaxes = image right, image up. -->
    <camera name="cam_ext" pos="1.15 -0.45 0.65" xyaxes="0.586 0.81 0 -0.485 0.351 0.801" fovy="58"/>

    <body name="link0" pos="0 0 0">
      <geom type="cylinder" size="0.07 0.05" pos="0 0 0.05" class="dark"/>
      <geom type="capsule" fromto="0 0 0.1 0 0 0.2" size="0.06"/>
      <body name="link1" pos="0 0 0.333" gravcomp="1">
        <inertial pos="0 0 -0.07" mass="4.97" diaginertia="0.70 0.70 0.01"/>
        <joint name="joint1"/>
        <geom type="capsule" fromto="0 0 -0.14 0 0 0" size="0.06"/>
        <body name="link2" quat="1 -1 0 0" gravcomp="1">
          <inertial pos="0 -0.03 0" mass="0.65" diaginertia="0.028 0.026 0.008"/>
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom type="capsule" fromto="0 0 -0.06 0 0 0.06" size="0.06" class="dark"/>
          <geom type="capsule" fromto="0 0 0 0 -0.2 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="1 1 0 0" gravcomp="1">
            <inertial pos="0.03 0.04 -0.07" mass="3.23" diaginertia="0.037 0.036 0.011"/>
            <joint name="joint3"/>
            <geom type="capsule" fromto="0 0 -0.12 0 0 0" size="0.055"/>
            <geom type="capsule" fromto="0 0 0 0.0825 0 0" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" quat="1 1 0 0" gravcomp="1">
              <inertial pos="-0.05 0.1 0.03" mass="3.59" diaginertia="0.028 0.026 0.020"/>
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom type="capsule" fromto="0 0 -0.06 0 0 0.06" size="0.055" class="dark"/>
              <geom type="capsule" fromto="0 0 0 -0.0825 0.1 0" size="0.055"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="1 -1 0 0" gravcomp="1">
                <inertial pos="0 0.04 -0.04" mass="1.23" diaginertia="0.036 0.029 0.009"/>
                <joint name="joint5"/>
                <geom type="capsule" fromto="0 0 -0.28 0 0 -0.02" size="0.05"/>
                <body name="link6" quat="1 1 0 0" gravcomp="1">
                  <inertial pos="0.06 -0.01 -0.01" mass="1.67" diaginertia="0.005 0.004 0.002"/>
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom type="capsule" fromto="0 0 -0.05 0 0 0.03" size="0.05" class="dark"/>
                  <geom type="capsule" fromto="0 0 0 0.088 0 0" size="0.045"/>
                  <body name="link7" pos="0.088 0 0" quat="1 1 0 0" gravcomp="1">
                    <inertial pos="0.01 0 0.06" mass="0.74" diaginertia="0.013 0.010 0.005"/>
                    <joint name="joint7"/>
                    <geom type="cylinder" size="0.045 0.04" pos="0 0 0.05" class="dark"/>
                    <body name="hand" pos="0 0 0.107" quat="0.9238795 0 0 -0.3826834" gravcomp="1">
                      <inertial pos="0 0 0.03" mass="0.73" diaginertia="0.001 0.0025 0.0017"/>
                      <geom name="hand" type="box" size="0.025 0.095 0.028" pos="0 0 0.03"/>
                      <!-- Tool centre point between the finger pads (Panda TCP: 0.1034 m past the flange). -->
                      <site name="ee" pos="0 0 0.1034" size="0.005" rgba="1 1 0 0"/>
                      <!-- Wrist camera on the side of the hand, looking past the fingertips
                           (its view axis points from (0.065, 0, 0.03) at (0, 0, 0.14) in the hand). -->
                      <camera name="cam_wrist" pos="0.065 0 0.03" xyaxes="0 1 0 0.861 0 0.509" fovy="75"/>
                      <body name="left_finger" pos="0 0 0.0584" gravcomp="1">
                        <inertial pos="0 0.01 0.03" mass="0.015" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_left" class="finger"/>
                        <geom type="box" size="0.01 0.006 0.028" pos="0 0.0075 0.028" class="dark"/>
                        <geom name="left_pad" class="pad"/>
                      </body>
                      <body name="right_finger" pos="0 0 0.0584" quat="0 0 0 1" gravcomp="1">
                        <inertial pos="0 0.01 0.03" mass="0.015" diaginertia="2.4e-6 2.4e-6 7.5e-7"/>
                        <joint name="finger_right" class="finger"/>
                        <geom type="box" size="0.01 0.006 0.028" pos="0 0.0075 0.028" class="dark"/>
                        <geom name="right_pad" class="pad"/>
                      </body>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <actuator>
    <general name="actuator1" joint="joint1" gainprm="4500" biasprm="0 -4500 -80" ctrlrange="-2.8973 2.8973"/>
    <general name="actuator2" joint="joint2" gainprm="4500" biasprm="0 -4500 -80" ctrlrange="-1.7628 1.7628"/>
    <general name="actuator3" joint="joint3" gainprm="3500" biasprm="0 -3500 -60" ctrlrange="-2.8973 2.8973"/>
    <general name="actuator4" joint="joint4" gainprm="3500" biasprm="0 -3500 -60" ctrlrange="-3.0718 -0.0698"/>
    <general name="actuator5" joint="joint5" gainprm="2000" biasprm="0 -2000 -20" ctrlrange="-2.8973 2.8973"
             forcerange="-30 30"/>
    <general name="actuator6" joint="joint6" gainprm="2000" biasprm="0 -2000 -20" ctrlrange="-0.0175 3.7525"
             forcerange="-30 30"/>
    <general name="actuator7" joint="joint7" gainprm="2000" biasprm="0 -2000 -20" ctrlrange="-2.8973 2.8973"
             forcerange="-30 30"/>
    <general name="finger_left" class="finger" joint="finger_left"/>
    <general name="finger_right" class="finger" joint="finger_right"/>
  </actuator>
</mujoco>
