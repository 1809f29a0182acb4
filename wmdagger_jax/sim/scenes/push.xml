<!-- Push a soft 3x3 lattice "bag" into a target zone with a floating two-finger gripper.
     World frame: table top at z = 0, metres. Collision bits: 1 = table, 2 = object, 4 = gripper.
     Candidate contact pairs (MJX tests every one each substep, it has no broadphase): table x 9
     particles (plane-sphere), and the palm and 2 fingers x 9 particles (sphere-box): 36; the particles do not
     collide with each other, the fingers and the palm not with the table. The palm's 9 are a quarter
     of the contact constraint rows and were never active in 64 expert episodes (closest 2.7 cm);
     tasks/push.drop_palm_contacts drops them for an A/B (not the default: see there).
     The gripper body "hand" (free joint, gravity-compensated) is welded to the mocap body
     "hand_target"; its frame is the tool centre point (TCP): +z along the fingers, +x the finger
     opening direction. (MJX's kinematics does not move a mocap body's children, so the hand cannot
     itself be the mocap body.) -->
<mujoco model="push">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.005" iterations="4" ls_iterations="8" integrator="implicitfast" cone="pyramidal">
    <flag eulerdamp="disable"/>
  </option>
  <visual>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.65 0.65 0.65" specular="0 0 0"/>
  </visual>
  <asset>
    <!-- mjx.ray indexes mat_rgba, which must not be empty -->
    <material name="unused" rgba="1 1 1 1"/>
  </asset>
  <default>
    <geom solref="0.01 1" solimp="0.95 0.99 0.001" friction="0.8 0.01 0.001"/>
    <default class="particle">
      <joint type="slide" damping="0.05" armature="0.0005"/>
      <geom type="sphere" size="0.017" mass="0.02" rgba="0.9 0.45 0.15 1" contype="2" conaffinity="5" condim="3"/>
    </default>
    <default class="finger">
      <geom type="box" size="0.006 0.02 0.03" rgba="0.25 0.25 0.3 1" contype="4" conaffinity="2" condim="3" mass="0.05"/>
    </default>
  </default>
  <worldbody>
    <geom name="floor" type="plane" pos="0 0 -0.6" size="0 0 0.05" rgba="0.35 0.38 0.45 1" contype="0" conaffinity="0"/>
    <geom name="table" type="plane" size="0.5 0.5 0.05" rgba="0.75 0.72 0.65 1" contype="1" conaffinity="2"/>
    <body name="target" mocap="true" pos="0.15 0 0">
      <geom name="target_zone" type="box" size="0.05 0.05 0.0005" pos="0 0 0.0005" rgba="0.2 0.75 0.3 1" contype="0" conaffinity="0"/>
    </body>
    <body name="hand_target" mocap="true" pos="0 0 0.15" quat="0 1 0 0"/>
    <body name="hand" pos="0 0 0.15" quat="0 1 0 0" gravcomp="1">
      <freejoint name="hand"/>
      <inertial pos="0 0 -0.05" mass="0.5" diaginertia="0.002 0.002 0.002"/>
      <geom name="palm" type="box" pos="0 0 -0.065" size="0.05 0.015 0.008" rgba="0.3 0.3 0.35 1" contype="4" conaffinity="2"/>
      <camera name="eye" pos="0 0.07 -0.11" xyaxes="1 0 0 0 -0.8 -0.6" fovy="75"/>
      <body name="finger_l" pos="0.01 0 0" gravcomp="1">
        <joint name="finger_l" type="slide" axis="1 0 0" range="0 0.04" damping="2" armature="0.01"/>
        <geom name="finger_l" class="finger" pos="0 0 -0.028"/>
      </body>
      <body name="finger_r" pos="-0.01 0 0" gravcomp="1">
        <joint name="finger_r" type="slide" axis="-1 0 0" range="0 0.04" damping="2" armature="0.01"/>
        <geom name="finger_r" class="finger" pos="0 0 -0.028"/>
      </body>
    </body>
    <!-- PARTICLES -->
  </worldbody>
  <!-- TENDONS -->
  <equality>
    <weld name="hand_weld" body1="hand" body2="hand_target" relpose="0 0 0 1 0 0 0" solref="0.01 1" solimp="0.99 0.999 0.001"/>
  </equality>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="300" ctrlrange="0 0.04" forcerange="-20 20"/>
    <position name="finger_r" joint="finger_r" kp="300" ctrlrange="0 0.04" forcerange="-20 20"/>
  </actuator>
</mujoco>
