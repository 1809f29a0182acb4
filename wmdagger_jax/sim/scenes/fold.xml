<!-- Fold a cloth strip: 6 box segments (4 x 6 x 0.7 cm) joined by soft hinges about their width
     axis (a chain; MJX has no flex), root segment free. Body seg<i>'s frame sits at its near edge
     (the hinge), so d.xpos[seg3] is the fold line between the blue half (seg0-2) and the white
     half (seg3-5). Collision bits as pick_place.xml (segments do not collide with each other). Each segment
     collides through an invisible capsule along its width (box-box contacts with the 5 mm plate
     pushed it into the table instead of sideways); the visible box has no collision. The fingers
     are damped more than in the other scenes (30 vs 2) so they do not tunnel through the thin
     strip when closing. -->
<mujoco model="fold">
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
    <body name="hand_target" mocap="true" pos="0 0 0.15" quat="0 1 0 0"/>
    <body name="hand" pos="0 0 0.15" quat="0 1 0 0" gravcomp="1">
      <freejoint name="hand"/>
      <inertial pos="0 0 -0.05" mass="0.5" diaginertia="0.002 0.002 0.002"/>
      <geom name="palm" type="box" pos="0 0 -0.065" size="0.05 0.015 0.008" rgba="0.3 0.3 0.35 1" contype="4" conaffinity="2"/>
      <camera name="eye" pos="0 0.07 -0.11" xyaxes="1 0 0 0 -0.8 -0.6" fovy="75"/>
      <body name="finger_l" pos="0.01 0 0" gravcomp="1">
        <joint name="finger_l" type="slide" axis="1 0 0" range="0 0.04" damping="30" armature="0.01"/>
        <geom name="finger_l" class="finger" pos="0 0 -0.028"/>
      </body>
      <body name="finger_r" pos="-0.01 0 0" gravcomp="1">
        <joint name="finger_r" type="slide" axis="-1 0 0" range="0 0.04" damping="30" armature="0.01"/>
        <geom name="finger_r" class="finger" pos="0 0 -0.028"/>
      </body>
    </body>
    <body name="seg0" pos="-0.02 0 0.0035"><freejoint name="cloth"/>
      <geom name="seg0" type="box" size="0.02 0.03 0.0035" pos="0.02 0 0" mass="0.009" rgba="0.2 0.55 0.8 1" contype="0" conaffinity="0"/><geom name="seg0_col" class="obj" type="capsule" size="0.0035 0.0265" pos="0.02 0 0" euler="1.5708 0 0" mass="0.001" rgba="1 1 1 0"/>
      <body name="seg1" pos="0.04 0 0"><joint name="fold1" type="hinge" axis="0 1 0" stiffness="0.003" damping="0.002" armature="0.0002" range="-3.1 3.1"/>
        <geom name="seg1" type="box" size="0.02 0.03 0.0035" pos="0.02 0 0" mass="0.009" rgba="0.2 0.55 0.8 1" contype="0" conaffinity="0"/><geom name="seg1_col" class="obj" type="capsule" size="0.0035 0.0265" pos="0.02 0 0" euler="1.5708 0 0" mass="0.001" rgba="1 1 1 0"/>
        <body name="seg2" pos="0.04 0 0"><joint name="fold2" type="hinge" axis="0 1 0" stiffness="0.003" damping="0.002" armature="0.0002" range="-3.1 3.1"/>
          <geom name="seg2" type="box" size="0.02 0.03 0.0035" pos="0.02 0 0" mass="0.009" rgba="0.2 0.55 0.8 1" contype="0" conaffinity="0"/><geom name="seg2_col" class="obj" type="capsule" size="0.0035 0.0265" pos="0.02 0 0" euler="1.5708 0 0" mass="0.001" rgba="1 1 1 0"/>
          <body name="seg3" pos="0.04 0 0"><joint name="fold3" type="hinge" axis="0 1 0" stiffness="0.003" damping="0.002" armature="0.0002" range="-3.1 3.1"/>
            <geom name="seg3" type="box" size="0.02 0.03 0.0035" pos="0.02 0 0" mass="0.009" rgba="0.85 0.85 0.9 1" contype="0" conaffinity="0"/><geom name="seg3_col" class="obj" type="capsule" size="0.0035 0.0265" pos="0.02 0 0" euler="1.5708 0 0" mass="0.001" rgba="1 1 1 0"/>
            <body name="seg4" pos="0.04 0 0"><joint name="fold4" type="hinge" axis="0 1 0" stiffness="0.003" damping="0.002" armature="0.0002" range="-3.1 3.1"/>
              <geom name="seg4" type="box" size="0.02 0.03 0.0035" pos="0.02 0 0" mass="0.009" rgba="0.85 0.85 0.9 1" contype="0" conaffinity="0"/><geom name="seg4_col" class="obj" type="capsule" size="0.0035 0.0265" pos="0.02 0 0" euler="1.5708 0 0" mass="0.001" rgba="1 1 1 0"/>
              <body name="seg5" pos="0.04 0 0"><joint name="fold5" type="hinge" axis="0 1 0" stiffness="0.003" damping="0.002" armature="0.0002" range="-3.1 3.1"/>
                <geom name="seg5" type="box" size="0.02 0.03 0.0035" pos="0.02 0 0" mass="0.009" rgba="0.85 0.85 0.9 1" contype="0" conaffinity="0"/><geom name="seg5_col" class="obj" type="capsule" size="0.0035 0.0265" pos="0.02 0 0" euler="1.5708 0 0" mass="0.001" rgba="1 1 1 0"/>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <equality>
    <weld name="hand_weld" body1="hand" body2="hand_target" relpose="0 0 0 1 0 0 0" solref="0.01 1" solimp="0.99 0.999 0.001"/>
  </equality>
  <actuator>
    <position name="finger_l" joint="finger_l" kp="300" ctrlrange="0 0.04" forcerange="-20 20"/>
    <position name="finger_r" joint="finger_r" kp="300" ctrlrange="0 0.04" forcerange="-20 20"/>
  </actuator>
</mujoco>
