<!-- Pick a rigid object (one of 5 variants: 3 seen, 2 unseen) and drop it into a bin.
     Table top at z = 0, metres. Collision bits: 1 = table and bin, 2 = objects, 4 = gripper (the
     gripper does not collide with the table or the bin walls). Gripper-bin contacts are left off on
     purpose: MJX (impl="jax") has no dynamic broadphase, so every candidate geom pair costs a full
     narrowphase and solver rows on every step, touching or not. Measured (2026-12-13, CPU, mjx 3.17):
     giving the 5 bin boxes conaffinity 6 (palm + 2 fingers x 5 boxes = 15 box-box pairs) raised the
     contact slots 135 -> 195 and the HLO flops of one mjx.step 3.5e7 -> 5.0e7 (+43%; fingers vs the
     4 side walls only: 167 slots, +23%), CPU physics steps/s fell 23% (8 envs, interleaved runs) and
     the rollout's compile time doubled. The experts never bring the gripper near the walls (they carry
     at 11 cm and drop from above), so only play data and learned policies can pass a finger through a
     wall; objects do collide with the bin. Unused variants are parked off-table
     at x >= 1 m (out of view, resting on the infinite table plane). The bin is a mocap body so its
     position is randomised per episode. Gripper: see push.xml. -->
<mujoco model="pick_place">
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
    <geom solref="0.01 1" solimp="0.95 0.99 0.001" friction="1.0 0.01 0.001"/>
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
    <body name="bin" mocap="true" pos="0.12 0 0">
      <geom name="bin_floor" class="wall" size="0.07 0.07 0.003" pos="0 0 0.003" rgba="0.45 0.3 0.18 1"/>
      <geom name="bin_n" class="wall" size="0.07 0.004 0.025" pos="0 0.066 0.025"/>
      <geom name="bin_s" class="wall" size="0.07 0.004 0.025" pos="0 -0.066 0.025"/>
      <geom name="bin_e" class="wall" size="0.004 0.062 0.025" pos="0.066 0 0.025"/>
      <geom name="bin_w" class="wall" size="0.004 0.062 0.025" pos="-0.066 0 0.025"/>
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
    <body name="obj0" pos="1.0 1.0 0.02"><freejoint name="obj0"/>
      <geom name="obj0" class="obj" type="box" size="0.02 0.02 0.02" rgba="0.85 0.15 0.12 1"/></body>
    <body name="obj1" pos="1.2 1.0 0.02"><freejoint name="obj1"/>
      <geom name="obj1" class="obj" type="box" size="0.015 0.03 0.02" rgba="0.15 0.3 0.85 1"/></body>
    <body name="obj2" pos="1.4 1.0 0.016"><freejoint name="obj2"/>
      <geom name="obj2" class="obj" type="capsule" size="0.016 0.025" euler="0 1.5708 0" rgba="0.15 0.7 0.25 1"/></body>
    <body name="obj3" pos="1.6 1.0 0.02"><freejoint name="obj3"/>
      <geom name="obj3" class="obj" type="sphere" size="0.02" rgba="0.9 0.8 0.1 1"/></body>
    <body name="obj4" pos="1.8 1.0 0.015"><freejoint name="obj4"/>
      <geom name="obj4" class="obj" type="box" size="0.028 0.014 0.015" rgba="0.6 0.2 0.7 1"/></body>
  </worldbody>
  <equality>
    <weld name="hand_weld" body1="hand" body2="hand_target" relpose="0 0 0 1 0 0 0" solref="0.01 1" solimp="0.99 0.999 0.001"/>
  </equality>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="300" ctrlrange="0 0.04" forcerange="-20 20"/>
    <position name="finger_r" joint="finger_r" kp="300" ctrlrange="0 0.04" forcerange="-20 20"/>
  </actuator>
</mujoco>
