<!--
  HnuHand (Hunan University, the UniFucGrasp paper's third hand), right hand, written for UFG Studio.

  Joint origins and axes are those of the public UniFucGrasp URDF (hunan_hand.urdf), and so are the link and joint
  names (exports line up with UniFucGrasp). That URDF's limits are placeholders (+-3.14): the limits here are ours,
  chosen from human ranges of motion (see assets/hands/README.md). Geometry is ours: capsules and boxes.

  Frames: every body's frame has the palm convention's axes at q = 0 (the fingers' ankle bodies add their small
  fan-out as a rotation about the palm normal):
    x = distal (along the middle finger), z = out of the back of the hand (dorsal), y = z x x (towards the thumb).
  (The URDF's plam_link has z distal, x towards the thumb, y dorsal.) hand.toml's [palm] frame is K2J's construction
  on the wrist and MCP points, turned 18.6 deg about z from these axes (site palm_centre). Metres, radians.
  Joint axes keep the URDF's directions, so signs are the URDF's: *_pro_joint flexes with positive angles
  (li_pro_joint with negative ones), every *_mid_joint and *_dis_joint flexes with negative angles, th_pro_joint and
  th_mid_joint flex with positive angles, th_dis_joint with negative ones.

  Underactuated as the coupling of hand.toml says: 20 joints, 15 position actuators. Each finger's distal joint
  follows its middle joint (dis = 2/3 mid, the human DIP/PIP ratio), the thumb's distal joint follows its middle
  joint (th_dis = -th_mid, equal flexion), through joint equality constraints.

  Contact bits (contype / conaffinity):
    objects / world: 1 / 1 (MuJoCo default)    palm: 2 / 17    fingers: 8 / 1    thumb: 4 / 9
    distal phalanges (pads): fingers 24 / 1, thumb 20 / 9
  so every hand geom touches objects, the thumb touches the four fingers, the pads touch the palm (a fist closes on
  the palm, not through it), nothing else in the hand self-collides (neighbouring links would jam).
-->
<mujoco model="hnu">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.7 0.7 0.7" specular="0.1 0.1 0.1"/>
  </visual>

  <default>
    <default class="hnu">
      <joint type="hinge" damping="0.1" armature="0.001" frictionloss="0.002"/>
      <geom type="capsule" density="700" friction="1 0.005 0.0001" condim="4" solref="0.004 1"
            solimp="0.95 0.99 0.001" material="finger"/>
      <position kp="2" forcerange="-2 2"/>
      <equality solref="0.005 1" solimp="0.95 0.99 0.001"/>
      <site type="sphere" size="0.003" rgba="1 0.3 0.1 1" group="4"/>
      <default class="palm">
        <geom type="box" contype="2" conaffinity="17" material="palm"/>
      </default>
      <default class="finger">
        <geom size="0.0095" contype="8" conaffinity="1"/>
      </default>
      <default class="thumb">
        <geom size="0.0095" contype="4" conaffinity="9"/>
      </default>
      <default class="visual">
        <geom contype="0" conaffinity="0" material="joint"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="palm" rgba="0.3 0.33 0.4 1"/>
    <material name="finger" rgba="0.55 0.56 0.6 1"/>
    <material name="pad" rgba="0.85 0.85 0.88 1"/>
    <material name="joint" rgba="0.7 0.6 0.3 1"/>
  </asset>

  <worldbody>
    <body name="plam_link" childclass="hnu" gravcomp="1">
      <!-- palm shell, following the URDF palm's profile: 10 cm wide, 8 cm deep at the heel, its palmar face rising
           towards the knuckle housing (palmar face at z = -0.033 up to x = 0.065, -0.02 to 0.09, -0.009 at the MCPs) -->
      <geom name="plam_geom" class="palm" pos="0.0325 0.0005 0.007" size="0.0325 0.0505 0.040" mass="0.13"/>
      <geom name="plam_front_geom" class="palm" pos="0.0775 0.0005 0.013" size="0.0125 0.0515 0.033"/>
      <geom name="plam_knuckle_geom" class="palm" pos="0.0975 0.0 0.017" size="0.0075 0.048 0.026"/>
      <site name="palm_centre" pos="0.09041 -0.00037 0.00598" quat="0.986446 -0.00205 -0.031937 0.160937" size="0.004" rgba="0.1 0.6 1 1"/>

      <!-- thumb: th_ankle rotates the thumb about the palm's long axis (opposition), th_pro, th_mid, th_dis flex it.
           Distal phalanx along r = (0.753, 0.648, -0.114); its pad faces n = (0.658, -0.742, 0.131) at q = 0. -->
      <body name="th_ankle_link" pos="0.038471 0.029978 -0.019568" gravcomp="1">
        <joint name="th_ankle_joint" axis="-1 0 0" range="-0.2 1.5"/>
        <geom name="th_ankle_geom" class="thumb" size="0.009" fromto="0 0.002 0 0 0.014 -0.0026"/>
        <body name="th_pro_link" pos="0 0.016133 -0.002946" gravcomp="1">
          <joint name="th_pro_joint" axis="0 -0.173643 -0.984809" range="-0.2 1.2"/>
          <geom name="th_pro_geom" class="thumb" fromto="0.00311 0.00373 -0.00067 0.02801 0.03353 -0.006"/>
          <body name="th_mid_link" pos="0.031121 0.037256 -0.006671" gravcomp="1">
            <joint name="th_mid_joint" axis="0 -0.173643 -0.984809" range="-0.1 1.1"/>
            <geom name="th_mid_geom" class="thumb" fromto="0.0029 0.0025 -0.00044 0.0261 0.02245 -0.00396"/>
            <body name="th_dis_link" pos="0.028995 0.024945 -0.004398" gravcomp="1">
              <joint name="th_dis_joint" axis="0 0.173643 0.984809" range="-1.1 0.1"/>
              <geom name="th_dis_geom" class="thumb" material="pad" contype="20" fromto="0.00301 0.00259 -0.00046 0.02259 0.01944 -0.00343"/>
              <site name="th_tip" pos="0.02583 0.0098 -0.00173"/>
            </body>
          </body>
        </body>
      </body>

      <!-- index: ankle = abduction about the palm normal, then pro (MCP), mid (PIP), dis (DIP) flexion -->
      <body name="in_ankle_link" pos="0.11078 0.040291 0.011519" quat="0.999018 0 0 0.044311" gravcomp="1">
        <joint name="in_ankle_joint" axis="0 0 -1" range="-0.35 0.35"/>
        <geom name="in_ankle_geom" class="visual" type="sphere" size="0.008" mass="0.0025"/>
        <body name="in_pro_link" pos="0 0 -0.00399" gravcomp="1">
          <joint name="in_pro_joint" axis="0 1 0" range="-0.26 1.57"/>
          <geom name="in_pro_geom" class="finger" fromto="0.005 0 0 0.044 0 0"/>
          <body name="in_mid_link" pos="0.049 0 0" gravcomp="1">
            <joint name="in_mid_joint" axis="0 -1 0" range="-1.75 0.05"/>
            <geom name="in_mid_geom" class="finger" fromto="0.004 0 0 0.0275 0 0"/>
            <body name="in_dis_link" pos="0.0315 0 0" gravcomp="1">
              <joint name="in_dis_joint" axis="0 -1 0" range="-1.2 0.05"/>
              <geom name="in_dis_geom" class="finger" material="pad" contype="24" fromto="0.004 0 0 0.031 0 0"/>
              <site name="in_tip" pos="0.028 0 -0.0095"/>
            </body>
          </body>
        </body>
      </body>

      <!-- middle: ankle = abduction about the palm normal, then pro (MCP), mid (PIP), dis (DIP) flexion -->
      <body name="mi_ankle_link" pos="0.12507 0.01125 0.011419" gravcomp="1">
        <joint name="mi_ankle_joint" axis="0 0 1" range="-0.35 0.35"/>
        <geom name="mi_ankle_geom" class="visual" type="sphere" size="0.008" mass="0.0025"/>
        <body name="mi_pro_link" pos="0 0 -0.00389" gravcomp="1">
          <joint name="mi_pro_joint" axis="0 1 0" range="-0.26 1.57"/>
          <geom name="mi_pro_geom" class="finger" fromto="0.005 0 0 0.044 0 0"/>
          <body name="mi_mid_link" pos="0.049 0 0" gravcomp="1">
            <joint name="mi_mid_joint" axis="0 -1 0" range="-1.75 0.05"/>
            <geom name="mi_mid_geom" class="finger" fromto="0.004 0 0 0.0275 0 0"/>
            <body name="mi_dis_link" pos="0.0315 0 0" gravcomp="1">
              <joint name="mi_dis_joint" axis="0 -1 0" range="-1.2 0.05"/>
              <geom name="mi_dis_geom" class="finger" material="pad" contype="24" fromto="0.004 0 0 0.031 0 0"/>
              <site name="mi_tip" pos="0.028 0 -0.0095"/>
            </body>
          </body>
        </body>
      </body>

      <!-- ring: ankle = abduction about the palm normal, then pro (MCP), mid (PIP), dis (DIP) flexion -->
      <body name="ri_ankle_link" pos="0.11429 -0.014598 0.0093" quat="0.999534 0 0 -0.030541" gravcomp="1">
        <joint name="ri_ankle_joint" axis="0 0 1" range="-0.35 0.35"/>
        <geom name="ri_ankle_geom" class="visual" type="sphere" size="0.008" mass="0.0025"/>
        <body name="ri_pro_link" pos="0 0 -0.00189" gravcomp="1">
          <joint name="ri_pro_joint" axis="0 1 0" range="-0.26 1.57"/>
          <geom name="ri_pro_geom" class="finger" fromto="0.005 0 0 0.044 0 0"/>
          <body name="ri_mid_link" pos="0.049 0 0" gravcomp="1">
            <joint name="ri_mid_joint" axis="0 -1 0" range="-1.75 0.05"/>
            <geom name="ri_mid_geom" class="finger" fromto="0.004 0 0 0.0275 0 0"/>
            <body name="ri_dis_link" pos="0.0315 0 0" gravcomp="1">
              <joint name="ri_dis_joint" axis="0 -1 0" range="-1.2 0.05"/>
              <geom name="ri_dis_geom" class="finger" material="pad" contype="24" fromto="0.004 0 0 0.031 0 0"/>
              <site name="ri_tip" pos="0.028 0 -0.0095"/>
            </body>
          </body>
        </body>
      </body>

      <!-- little: ankle = abduction about the palm normal, then pro (MCP), mid (PIP), dis (DIP) flexion -->
      <body name="li_ankle_link" pos="0.10193 -0.038811 0.0093" quat="0.998135 0 0 -0.061048" gravcomp="1">
        <joint name="li_ankle_joint" axis="0 0 1" range="-0.35 0.35"/>
        <geom name="li_ankle_geom" class="visual" type="sphere" size="0.008" mass="0.0025"/>
        <body name="li_pro_link" pos="0 0 -0.00189" gravcomp="1">
          <joint name="li_pro_joint" axis="0 -1 0" range="-1.57 0.26"/>
          <geom name="li_pro_geom" class="finger" fromto="0.005 0 0 0.044 0 0"/>
          <body name="li_mid_link" pos="0.049 0 0" gravcomp="1">
            <joint name="li_mid_joint" axis="0 -1 0" range="-1.75 0.05"/>
            <geom name="li_mid_geom" class="finger" fromto="0.004 0 0 0.0275 0 0"/>
            <body name="li_dis_link" pos="0.0315 0 0" gravcomp="1">
              <joint name="li_dis_joint" axis="0 -1 0" range="-1.2 0.05"/>
              <geom name="li_dis_geom" class="finger" material="pad" contype="24" fromto="0.004 0 0 0.031 0 0"/>
              <site name="li_tip" pos="0.028 0 -0.0095"/>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- underactuation: distal joints follow the middle ones -->
  <equality>
    <joint name="th_dis_follows_mid" class="hnu" joint1="th_dis_joint" joint2="th_mid_joint" polycoef="0 -1 0 0 0"/>
    <joint name="in_dis_follows_mid" class="hnu" joint1="in_dis_joint" joint2="in_mid_joint" polycoef="0 0.666667 0 0 0"/>
    <joint name="mi_dis_follows_mid" class="hnu" joint1="mi_dis_joint" joint2="mi_mid_joint" polycoef="0 0.666667 0 0 0"/>
    <joint name="ri_dis_follows_mid" class="hnu" joint1="ri_dis_joint" joint2="ri_mid_joint" polycoef="0 0.666667 0 0 0"/>
    <joint name="li_dis_follows_mid" class="hnu" joint1="li_dis_joint" joint2="li_mid_joint" polycoef="0 0.666667 0 0 0"/>
  </equality>

  <!-- 15 drives, each a position servo on its joint (radians, the URDF's sign convention) -->
  <actuator>
    <position name="th_ankle_act" class="hnu" joint="th_ankle_joint" ctrlrange="-0.2 1.5" kp="3"/>
    <position name="th_pro_act" class="hnu" joint="th_pro_joint" ctrlrange="-0.2 1.2" kp="3"/>
    <position name="th_mid_act" class="hnu" joint="th_mid_joint" ctrlrange="-0.1 1.1" kp="3"/>
    <position name="in_ankle_act" class="hnu" joint="in_ankle_joint" ctrlrange="-0.35 0.35"/>
    <position name="in_pro_act" class="hnu" joint="in_pro_joint" ctrlrange="-0.26 1.57"/>
    <position name="in_mid_act" class="hnu" joint="in_mid_joint" ctrlrange="-1.75 0.05"/>
    <position name="mi_ankle_act" class="hnu" joint="mi_ankle_joint" ctrlrange="-0.35 0.35"/>
    <position name="mi_pro_act" class="hnu" joint="mi_pro_joint" ctrlrange="-0.26 1.57"/>
    <position name="mi_mid_act" class="hnu" joint="mi_mid_joint" ctrlrange="-1.75 0.05"/>
    <position name="ri_ankle_act" class="hnu" joint="ri_ankle_joint" ctrlrange="-0.35 0.35"/>
    <position name="ri_pro_act" class="hnu" joint="ri_pro_joint" ctrlrange="-0.26 1.57"/>
    <position name="ri_mid_act" class="hnu" joint="ri_mid_joint" ctrlrange="-1.75 0.05"/>
    <position name="li_ankle_act" class="hnu" joint="li_ankle_joint" ctrlrange="-0.35 0.35"/>
    <position name="li_pro_act" class="hnu" joint="li_pro_joint" ctrlrange="-1.57 0.26"/>
    <position name="li_mid_act" class="hnu" joint="li_mid_joint" ctrlrange="-1.75 0.05"/>
  </actuator>
</mujoco>
