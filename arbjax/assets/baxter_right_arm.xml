<!--
  One Baxter arm (the right one) on its torso and pedestal, above a table, authored for arbjax.

  Every kinematic number below is a published fact of Rethink Robotics' baxter_description URDF
  (release 1.2.0, baxter_base.urdf.xacro), as collected in shared/facts/baxter-kinematics.md:
  joint origins (`pos` = URDF joint xyz, `euler` = URDF joint rpy), joint axes (every joint turns
  about its own local z) and joint limits (`range`). With eulerseq="XYZ" (fixed axes) MuJoCo's
  euler angles compose as R = Rz(yaw) Ry(pitch) Rx(roll), exactly URDF's rpy convention, so the
  URDF numbers are written here unchanged.

  The frame of the world is Baxter's `base` (torso) frame: x forward, y to the robot's left,
  z up. Link capsules join consecutive joint origins, with radii chosen to match the real links'
  housings (about 7 cm at the shoulder, 6 cm upper arm, 5 cm forearm, 4.5 cm wrist). The
  parallel gripper (not in baxter_base.urdf.xacro) is ours: two 8 cm fingers on a body whose
  collision capsule (radius 3 cm) covers the fingers down to the tool point; the tool point is 15 cm beyond `right_hand` along its z axis, between the finger tips.

  The goal objects and the obstacle are placed by the environment's `reset`; the positions
  here are the centres of their sampling ranges and only used for pictures.
-->
<mujoco model="arbjax_baxter_right_arm">
  <compiler angle="radian" eulerseq="XYZ" autolimits="true"/>
  <option timestep="0.1" gravity="0 0 0"/>

  <default>
    <joint type="hinge" axis="0 0 1" limited="true" damping="1"/>
    <geom contype="0" conaffinity="0" rgba="0.75 0.1 0.1 1"/>
  </default>

  <worldbody>
    <!-- Static geometry: pedestal below the torso (base frame origin about 0.93 m above floor). -->
    <geom name="pedestal" type="cylinder" pos="0 0 -0.62" size="0.16 0.31" rgba="0.3 0.3 0.3 1"/>
    <geom name="torso" type="box" pos="-0.06 0 0.25" size="0.14 0.16 0.34" rgba="0.35 0.35 0.38 1"/>
    <!-- Table: its 50 cm x 50 cm workspace is centred at (0.45, -0.35); top at z = -0.40. -->
    <geom name="table" type="box" pos="0.45 -0.35 -0.42" size="0.30 0.30 0.02" rgba="0.55 0.4 0.25 1"/>
    <!-- Goal objects on the far edge and the obstacle (positions set by reset). -->
    <geom name="goal0" type="cylinder" pos="0.65 -0.53 -0.35" size="0.025 0.05" rgba="0.9 0.2 0.2 1"/>
    <geom name="goal1" type="cylinder" pos="0.65 -0.35 -0.35" size="0.025 0.05" rgba="0.2 0.7 0.2 1"/>
    <geom name="goal2" type="cylinder" pos="0.65 -0.17 -0.35" size="0.025 0.05" rgba="0.2 0.3 0.9 1"/>
    <geom name="obstacle" type="cylinder" pos="0.45 -0.35 -0.15" size="0.04 0.25" rgba="0.5 0.5 0.5 1"/>

    <!-- right_arm_mount: fixed joint, URDF xyz 0.024645 -0.219645 0.118588, rpy 0 0 -0.7854. -->
    <body name="right_arm_mount" pos="0.024645 -0.219645 0.118588" euler="0 0 -0.7854">
      <!-- s0 (right_upper_shoulder): xyz 0.055695 0 0.011038, rpy 0 0 0. -->
      <body name="right_upper_shoulder" pos="0.055695 0 0.011038" euler="0 0 0">
        <joint name="s0" range="-1.70168 1.70168"/>
        <geom name="upper_shoulder" type="capsule" fromto="0 0 0 0.069 0 0.27035" size="0.07"/>
        <!-- s1 (right_lower_shoulder): xyz 0.069 0 0.27035, rpy -pi/2 0 0. -->
        <body name="right_lower_shoulder" pos="0.069 0 0.27035" euler="-1.57079632679 0 0">
          <joint name="s1" range="-2.147 1.047"/>
          <geom name="lower_shoulder" type="capsule" fromto="0 0 0 0.102 0 0" size="0.07"/>
          <!-- e0 (right_upper_elbow): xyz 0.102 0 0, rpy pi/2 0 pi/2. -->
          <body name="right_upper_elbow" pos="0.102 0 0" euler="1.57079632679 0 1.57079632679">
            <joint name="e0" range="-3.05418 3.05418"/>
            <geom name="upper_elbow" type="capsule" fromto="0 0 0 0.069 0 0.26242" size="0.06"/>
            <!-- e1 (right_lower_elbow): xyz 0.069 0 0.26242, rpy -pi/2 -pi/2 0. -->
            <body name="right_lower_elbow" pos="0.069 0 0.26242" euler="-1.57079632679 -1.57079632679 0">
              <joint name="e1" range="-0.05 2.618"/>
              <geom name="lower_elbow" type="capsule" fromto="0 0 0 0.10359 0 0" size="0.06"/>
              <!-- w0 (right_upper_forearm): xyz 0.10359 0 0, rpy pi/2 0 pi/2. -->
              <body name="right_upper_forearm" pos="0.10359 0 0" euler="1.57079632679 0 1.57079632679">
                <joint name="w0" range="-3.059 3.059"/>
                <geom name="upper_forearm" type="capsule" fromto="0 0 0 0.01 0 0.2707" size="0.05"/>
                <!-- w1 (right_lower_forearm): xyz 0.01 0 0.2707, rpy -pi/2 -pi/2 0. -->
                <body name="right_lower_forearm" pos="0.01 0 0.2707" euler="-1.57079632679 -1.57079632679 0">
                  <joint name="w1" range="-1.5708 2.094"/>
                  <geom name="lower_forearm" type="capsule" fromto="0 0 0 0.115975 0 0" size="0.045"/>
                  <!-- w2 (right_wrist): xyz 0.115975 0 0, rpy pi/2 0 pi/2. -->
                  <body name="right_wrist" pos="0.115975 0 0" euler="1.57079632679 0 1.57079632679">
                    <joint name="w2" range="-3.059 3.059"/>
                    <geom name="wrist" type="capsule" fromto="0 0 0 0 0 0.11355" size="0.04"/>
                    <!-- right_hand: fixed joint, xyz 0 0 0.11355, rpy 0 0 0. -->
                    <body name="right_hand" pos="0 0 0.11355" euler="0 0 0">
                      <!-- Our parallel gripper: body capsule, two fingers, tool point at 0.15 m. -->
                      <geom name="gripper" type="capsule" fromto="0 0 0 0 0 0.12" size="0.03" rgba="0.2 0.2 0.2 1"/>
                      <geom name="finger_left" type="box" pos="0 0.025 0.11" size="0.008 0.006 0.04" rgba="0.2 0.2 0.2 1"/>
                      <geom name="finger_right" type="box" pos="0 -0.025 0.11" size="0.008 0.006 0.04" rgba="0.2 0.2 0.2 1"/>
                      <site name="tool" pos="0 0 0.15" size="0.01"/>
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
</mujoco>
