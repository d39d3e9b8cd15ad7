<!-- Bimanual ViperX-300 (ALOHA) built from primitives for MJX.
     Kinematic offsets and joint ranges follow the ViperX-300 6-DoF arm (as in ACT / gym-aloha);
     world frame follows ACT: table top at z=0, arms at x=-/+0.469, y=0.5, facing each other along x.
     Only the finger pads, the task objects and the table collide, and only through explicit <pair>s
     declared in the task files: every geom here has contype=conaffinity=0. -->
<mujoco model="aloha_robot">
  <compiler angle="radian" autolimits="true"/>
  <!-- 4 substeps of 5 ms per 20 ms control step; implicitfast integrates the actuator/joint damping
       implicitly so the stiff position servos stay stable at this step; Newton converges in few
       iterations on this small system, and a short line search keeps the MJX while-loops cheap. -->
  <option timestep="0.005" integrator="implicitfast" solver="Newton" iterations="6" ls_iterations="6"
          cone="pyramidal" tolerance="1e-6"/>
  <size memory="1M"/>
  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6" specular="0.1 0.1 0.1"/>
    <global offwidth="640" offheight="480"/>
  </visual>

  <default>
    <geom contype="0" conaffinity="0" condim="3" rgba="0.12 0.12 0.12 1"/>
    <joint limited="true"/>
    <default class="link">
      <geom type="capsule" rgba="0.12 0.12 0.12 1"/>
    </default>
    <default class="servo">
      <geom type="box" rgba="0.25 0.25 0.27 1"/>
    </default>
    <default class="pad">
      <geom type="box" size="0.025 0.005 0.012" rgba="0.75 0.75 0.78 1" friction="1 0.005 0.0001"
            solref="0.01 1"/>
    </default>
    <default class="finger">
      <joint type="slide" axis="0 1 0" damping="0.5" armature="0.01"/>
    </default>
  </default>

  <worldbody>
    <light name="top_light" pos="0 0.3 1.5" dir="0 0.2 -1" diffuse="0.7 0.7 0.7" directional="true"/>
    <geom name="table" type="box" pos="0 0.5 -0.02" size="0.75 0.45 0.02" rgba="0.55 0.47 0.38 1"
          friction="1 0.005 0.0001"/>
    <!-- Fixed cameras (xyaxes = image right, image up). cam_high looks down from the front top
         frame, cam_low looks across the table from the front edge. -->
    <camera name="cam_high" pos="0 0.05 0.75" xyaxes="1 0 0 0 0.857 0.514" fovy="60"/>
    <camera name="cam_low" pos="0 0.0 0.12" xyaxes="1 0 0 0 0.154 0.988" fovy="65"/>

    <!-- ================= left arm ================= -->
    <body name="left/base_link" pos="-0.469 0.5 0">
      <geom class="servo" pos="0 0 0.035" size="0.055 0.055 0.035"/>
      <body name="left/shoulder_link" pos="0 0 0.079">
        <inertial pos="0 0 0.012" mass="0.80" diaginertia="0.0012 0.0011 0.0009"/>
        <joint name="left/waist" axis="0 0 1" range="-3.14158 3.14158" damping="1" armature="0.1"/>
        <geom class="servo" pos="0 0 0.02" size="0.035 0.04 0.03"/>
        <body name="left/upper_arm_link" pos="0 0 0.04805">
          <inertial pos="0.02 0 0.226" mass="0.79" diaginertia="0.0091 0.0089 0.0008"/>
          <joint name="left/shoulder" axis="0 1 0" range="-1.85005 1.25664" damping="1" armature="0.2"/>
          <geom class="link" fromto="0 0 0 0 0 0.3" size="0.026"/>
          <geom class="link" fromto="0 0 0.3 0.05955 0 0.3" size="0.024"/>
          <body name="left/upper_forearm_link" pos="0.05955 0 0.3">
            <inertial pos="0.106 0 0" mass="0.32" diaginertia="0.0014 0.0013 0.00015"/>
            <joint name="left/elbow" axis="0 1 0" range="-1.76278 1.6057" damping="1" armature="0.1"/>
            <geom class="link" fromto="0 0 0 0.2 0 0" size="0.022"/>
            <body name="left/lower_forearm_link" pos="0.2 0 0">
              <inertial pos="0.051 0.0068 0" mass="0.41" diaginertia="0.0006 0.00055 0.00016"/>
              <joint name="left/forearm_roll" axis="1 0 0" range="-3.14158 3.14158" damping="0.2" armature="0.02"/>
              <geom class="link" fromto="0 0 0 0.1 0 0" size="0.02" rgba="0.2 0.2 0.2 1"/>
              <body name="left/wrist_link" pos="0.1 0 0">
                <inertial pos="0.047 0 0.011" mass="0.115" diaginertia="5.5e-05 4.6e-05 4.3e-05"/>
                <joint name="left/wrist_angle" axis="0 1 0" range="-1.8675 2.23402" damping="0.2" armature="0.02"/>
                <geom class="servo" pos="0.035 0 0" size="0.035 0.022 0.02"/>
                <body name="left/gripper_link" pos="0.069744 0 0">
                  <inertial pos="0.04 0 0.004" mass="0.25" diaginertia="0.0007 0.00065 0.00047"/>
                  <joint name="left/wrist_rotate" axis="1 0 0" range="-3.14158 3.14158" damping="0.1" armature="0.01"/>
                  <geom class="servo" pos="0.02 0 0" size="0.02 0.025 0.02"/>
                  <geom class="servo" pos="0.055 0 0" size="0.012 0.065 0.016" rgba="0.18 0.18 0.2 1"/>
                  <site name="left/ee" pos="0.0937 0 0" size="0.005" rgba="1 1 0 0"/>
                  <camera name="cam_left_wrist" pos="0.0 0 0.055" xyaxes="0 -1 0 0.447 0 0.894" fovy="75"/>
                  <body name="left/left_finger_link" pos="0.0687 0 0">
                    <inertial pos="0.025 -0.011 0" mass="0.035" diaginertia="2.5e-05 1.4e-05 1.2e-05"/>
                    <joint name="left/left_finger" class="finger" range="0.021 0.057"/>
                    <geom name="left/left_pad" class="pad" pos="0.025 -0.011 0"/>
                  </body>
                  <body name="left/right_finger_link" pos="0.0687 0 0">
                    <inertial pos="0.025 0.011 0" mass="0.035" diaginertia="2.5e-05 1.4e-05 1.2e-05"/>
                    <joint name="left/right_finger" class="finger" range="-0.057 -0.021"/>
                    <geom name="left/right_pad" class="pad" pos="0.025 0.011 0"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>

    <!-- ================= right arm (same chain, base turned 180 deg about z) ================= -->
    <body name="right/base_link" pos="0.469 0.5 0" quat="0 0 0 1">
      <geom class="servo" pos="0 0 0.035" size="0.055 0.055 0.035"/>
      <body name="right/shoulder_link" pos="0 0 0.079">
        <inertial pos="0 0 0.012" mass="0.80" diaginertia="0.0012 0.0011 0.0009"/>
        <joint name="right/waist" axis="0 0 1" range="-3.14158 3.14158" damping="1" armature="0.1"/>
        <geom class="servo" pos="0 0 0.02" size="0.035 0.04 0.03"/>
        <body name="right/upper_arm_link" pos="0 0 0.04805">
          <inertial pos="0.02 0 0.226" mass="0.79" diaginertia="0.0091 0.0089 0.0008"/>
          <joint name="right/shoulder" axis="0 1 0" range="-1.85005 1.25664" damping="1" armature="0.2"/>
          <geom class="link" fromto="0 0 0 0 0 0.3" size="0.026"/>
          <geom class="link" fromto="0 0 0.3 0.05955 0 0.3" size="0.024"/>
          <body name="right/upper_forearm_link" pos="0.05955 0 0.3">
            <inertial pos="0.106 0 0" mass="0.32" diaginertia="0.0014 0.0013 0.00015"/>
            <joint name="right/elbow" axis="0 1 0" range="-1.76278 1.6057" damping="1" armature="0.1"/>
            <geom class="link" fromto="0 0 0 0.2 0 0" size="0.022"/>
            <body name="right/lower_forearm_link" pos="0.2 0 0">
              <inertial pos="0.051 0.0068 0" mass="0.41" diaginertia="0.0006 0.00055 0.00016"/>
              <joint name="right/forearm_roll" axis="1 0 0" range="-3.14158 3.14158" damping="0.2" armature="0.02"/>
              <geom class="link" fromto="0 0 0 0.1 0 0" size="0.02" rgba="0.2 0.2 0.2 1"/>
              <body name="right/wrist_link" pos="0.1 0 0">
                <inertial pos="0.047 0 0.011" mass="0.115" diaginertia="5.5e-05 4.6e-05 4.3e-05"/>
                <joint name="right/wrist_angle" axis="0 1 0" range="-1.8675 2.23402" damping="0.2" armature="0.02"/>
                <geom class="servo" pos="0.035 0 0" size="0.035 0.022 0.02"/>
                <body name="right/gripper_link" pos="0.069744 0 0">
                  <inertial pos="0.04 0 0.004" mass="0.25" diaginertia="0.0007 0.00065 0.00047"/>
                  <joint name="right/wrist_rotate" axis="1 0 0" range="-3.14158 3.14158" damping="0.1" armature="0.01"/>
                  <geom class="servo" pos="0.02 0 0" size="0.02 0.025 0.02"/>
                  <geom class="servo" pos="0.055 0 0" size="0.012 0.065 0.016" rgba="0.18 0.18 0.2 1"/>
                  <site name="right/ee" pos="0.0937 0 0" size="0.005" rgba="1 1 0 0"/>
                  <camera name="cam_right_wrist" pos="0.0 0 0.055" xyaxes="0 -1 0 0.447 0 0.894" fovy="75"/>
                  <body name="right/left_finger_link" pos="0.0687 0 0">
                    <inertial pos="0.025 -0.011 0" mass="0.035" diaginertia="2.5e-05 1.4e-05 1.2e-05"/>
                    <joint name="right/left_finger" class="finger" range="0.021 0.057"/>
                    <geom name="right/left_pad" class="pad" pos="0.025 -0.011 0"/>
                  </body>
                  <body name="right/right_finger_link" pos="0.0687 0 0">
                    <inertial pos="0.025 0.011 0" mass="0.035" diaginertia="2.5e-05 1.4e-05 1.2e-05"/>
                    <joint name="right/right_finger" class="finger" range="-0.057 -0.021"/>
                    <geom name="right/right_pad" class="pad" pos="0.025 0.011 0"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- Joint-position servos. Stiffness follows ACT's ViperX gains for the big joints (800/1600/800);
       the wrist gains are raised from ACT's 10-50 so the scripted IK targets are tracked, with kv
       near critical damping given the armature. Closing targets below the finger range (ACT's
       normalised 0 = 0.01844 m) make a closed gripper squeeze with kp * gap. -->
  <actuator>
    <position name="left/waist" joint="left/waist" kp="800" kv="25" ctrlrange="-3.14158 3.14158" forcerange="-150 150"/>
    <position name="left/shoulder" joint="left/shoulder" kp="1600" kv="45" ctrlrange="-1.85005 1.25664" forcerange="-300 300"/>
    <position name="left/elbow" joint="left/elbow" kp="800" kv="20" ctrlrange="-1.76278 1.6057" forcerange="-100 100"/>
    <position name="left/forearm_roll" joint="left/forearm_roll" kp="100" kv="3" ctrlrange="-3.14158 3.14158" forcerange="-100 100"/>
    <position name="left/wrist_angle" joint="left/wrist_angle" kp="100" kv="3" ctrlrange="-1.8675 2.23402" forcerange="-50 50"/>
    <position name="left/wrist_rotate" joint="left/wrist_rotate" kp="50" kv="1.5" ctrlrange="-3.14158 3.14158" forcerange="-50 50"/>
    <position name="left/left_finger" joint="left/left_finger" kp="600" kv="10" ctrlrange="0.01844 0.058" forcerange="-20 20"/>
    <position name="left/right_finger" joint="left/right_finger" kp="600" kv="10" ctrlrange="-0.058 -0.01844" forcerange="-20 20"/>
    <position name="right/waist" joint="right/waist" kp="800" kv="25" ctrlrange="-3.14158 3.14158" forcerange="-150 150"/>
    <position name="right/shoulder" joint="right/shoulder" kp="1600" kv="45" ctrlrange="-1.85005 1.25664" forcerange="-300 300"/>
    <position name="right/elbow" joint="right/elbow" kp="800" kv="20" ctrlrange="-1.76278 1.6057" forcerange="-100 100"/>
    <position name="right/forearm_roll" joint="right/forearm_roll" kp="100" kv="3" ctrlrange="-3.14158 3.14158" forcerange="-100 100"/>
    <position name="right/wrist_angle" joint="right/wrist_angle" kp="100" kv="3" ctrlrange="-1.8675 2.23402" forcerange="-50 50"/>
    <position name="right/wrist_rotate" joint="right/wrist_rotate" kp="50" kv="1.5" ctrlrange="-3.14158 3.14158" forcerange="-50 50"/>
    <position name="right/left_finger" joint="right/left_finger" kp="600" kv="10" ctrlrange="0.01844 0.058" forcerange="-20 20"/>
    <position name="right/right_finger" joint="right/right_finger" kp="600" kv="10" ctrlrange="-0.058 -0.01844" forcerange="-20 20"/>
  </actuator>
</mujoco>
