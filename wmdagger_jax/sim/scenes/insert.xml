<!-- Insert a thin plate (7 x 1.2 x 6 cm) into a narrow slot (gap 18 mm: 3 mm each side; 10.4 cm
     long for the 7 cm plate). The slot (walls 4 cm high on a 8 mm base) is a mocap body so its pose
     is randomised per episode. Collision bits as pick_place.xml; the gripper does not collide with
     the slot. Left off on purpose (see pick_place.xml): giving the 5 slot boxes conaffinity 6 raised
     MJX's contact slots 36 -> 96 and the HLO flops of one mjx.step 2.6e6 -> 6.6e6 (+153%; fingers vs
     the 4 walls only: 68 slots, +82%), and CPU physics steps/s fell 64% (2465 -> 880, 8 envs,
     interleaved runs). With the plate fully inserted the expert's fingertips stay 3-7 mm above the
     wall tops (TCP 15 mm above the plate centre), so the expert never needs these contacts; the
     plate itself collides with the slot. -->
<mujoco model="insert">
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
    <geom solref="0.01 1" solimp="0.95 0.99 0.001" friction="1.2 0.01 0.001"/>
    <default class="obj">
      <geom contype="2" conaffinity="5" condim="3" mass="0.05"/>
    </default>
    <default class="wall">
      <geom type="box" rgba="0.55 0.35 0.2 1" contype="1" conaffinity="2"/>
    </default>
    <default class="finger">
      <geom type="box" size="0.006 0.02 0.03" rgba="0.25 0.25 0.3 1" contype="4" conaffinity="2" condim="3" mass="0.05"/>
    </default>
  </default>
  <worldbody>
    <geom name="floor" type="plane" pos="0 0 -0.6" size="0 0 0.05" rgba="0.35 0.38 0.45 1" contype="0" conaffinity="0"/>
    <geom name="table" type="plane" size="0.5 0.5 0.05" rgba="0.75 0.72 0.65 1" contype="1" conaffinity="2"/>
    <!-- the slot: two walls along x with an 18 mm gap for the 12 mm plate (3 mm each side) -->
    <body name="slot" mocap="true" pos="0.12 0 0">
      <geom name="slot_base" class="wall" size="0.06 0.04 0.004" pos="0 0 0.004" rgba="0.3 0.45 0.6 1"/>
      <geom name="slot_n" class="wall" size="0.06 0.011 0.02" pos="0 0.02 0.024" rgba="0.3 0.45 0.6 1"/>
      <geom name="slot_s" class="wall" size="0.06 0.011 0.02" pos="0 -0.02 0.024" rgba="0.3 0.45 0.6 1"/>
      <geom name="slot_e" class="wall" size="0.004 0.009 0.02" pos="0.056 0 0.024" rgba="0.3 0.45 0.6 1"/>
      <geom name="slot_w" class="wall" size="0.004 0.009 0.02" pos="-0.056 0 0.024" rgba="0.3 0.45 0.6 1"/>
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
    <body name="plate" pos="-0.08 0 0.03"><freejoint name="plate"/>
      <geom name="plate" class="obj" type="box" size="0.035 0.006 0.03" mass="0.04" rgba="0.85 0.55 0.1 1"/></body>
  </worldbody>
  <equality>
    <weld name="hand_weld" body1="hand" body2="hand_target" relpose="0 0 0 1 0 0 0" solref="0.01 1" solimp="0.99 0.999 0.001"/>
  </equality>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="300" ctrlrange="0 0.04" forcerange="-20 20"/>
    <position name="finger_r" joint="finger_r" kp="300" ctrlrange="0 0.04" forcerange="-20 20"/>
  </actuator>
</mujoco>
