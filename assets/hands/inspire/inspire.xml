<!--
  InspireHand RH56 (right hand), written for UFG Studio from public kinematic facts.

  Frames: every body's frame has the palm convention's axes at q = 0 except the four finger bases, which carry the
  small fan-out (splay) of the real hand as a rotation about the palm normal.
    x = distal (along the middle finger), z = out of the back of the hand (dorsal), y = z x x (towards the thumb).
  The body "palm" has its origin at the wrist flange, on the flange axis. hand.toml's [palm] frame is K2J's
  construction on the wrist and MCP points, turned 25.5 deg about z from these axes (site palm_centre).
  Metres, radians.

  Kinematics (joint origins, axes, ranges) follow the robosuite InspireRightHand model (see assets/hands/README.md).
  Geometry is ours: capsules for the phalanges, boxes for the palm. 12 hinge joints, 6 position actuators; the
  proximal -> intermediate linkage of every finger (and pitch -> intermediate -> distal of the thumb) is realised
  with joint equality constraints carrying the ratios of the real linkage.

  Contact bits (contype / conaffinity):
    objects / world: 1 / 1 (MuJoCo default)     palm: 2 / 17     fingers: 8 / 1     thumb: 4 / 9
    distal phalanges (pads): fingers 24 / 1, thumb 20 / 9
  so every hand geom touches objects, the thumb touches the four fingers (no pass-through in a fist or a pinch), the
  pads touch the palm (a fist closes on the palm, not through it), and nothing else in the hand collides with itself
  (neighbouring phalanges, palm and finger bases would otherwise jam).
-->
<mujoco model="inspire">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.7 0.7 0.7" specular="0.1 0.1 0.1"/>
  </visual>

  <default>
    <default class="inspire">
      <joint type="hinge" axis="0 1 0" damping="0.15" armature="0.002" frictionloss="0.002"/>
      <geom type="capsule" density="1100" friction="1 0.005 0.0001" condim="4" solref="0.004 1"
            solimp="0.95 0.99 0.001" material="finger"/>
      <position kp="5" forcerange="-1.5 1.5"/>
      <equality solref="0.005 1" solimp="0.95 0.99 0.001"/>
      <site type="sphere" size="0.003" rgba="1 0.3 0.1 1" group="4"/>
      <default class="palm">
        <geom type="box" contype="2" conaffinity="17" material="palm"/>
      </default>
      <default class="finger">
        <geom size="0.0075" contype="8" conaffinity="1"/>
      </default>
      <default class="thumb">
        <geom size="0.0085" contype="4" conaffinity="9"/>
      </default>
      <default class="proximal">
        <joint range="0 1.62"/>
        <position ctrlrange="0 1.62"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="palm" rgba="0.35 0.36 0.4 1"/>
    <material name="finger" rgba="0.55 0.56 0.6 1"/>
    <material name="pad" rgba="0.85 0.85 0.88 1"/>
  </asset>

  <worldbody>
    <body name="palm" childclass="inspire" gravcomp="1">
      <!-- Palm housing: wrist flange to the knuckle row, the actuators live in it (mass of the real hand ~0.54 kg). -->
      <geom name="palm_box" class="palm" pos="0.0485 -0.002 -0.0003" size="0.0485 0.0405 0.0225" mass="0.35"/>
      <!-- the palm frame of hand.toml: K2J's construction on the wrist flange centre and the four MCP joint centres -->
      <site name="palm_centre" pos="0.08397 0.00269 0.00183" quat="0.975326 -0.002272 -0.010532 0.220508" size="0.004"
            rgba="0.1 0.6 1 1"/>

      <!-- Thumb: yaw (rotation about the palm's long axis, opposition), then three flexion joints in one plane. -->
      <body name="thumb_base" pos="0.0375 0.02045 -0.01496" gravcomp="1">
        <joint name="thumb_yaw" axis="-1 0 0" range="0 1.3"/>
        <geom name="thumb_base_geom" class="thumb" fromto="0 0 0 -0.00925 0.00881 -0.01089" size="0.008"/>
        <body name="thumb_proximal" pos="-0.00925 0.00881 -0.01089" gravcomp="1">
          <joint name="thumb_pitch" axis="0 -0.28 -0.96" range="0 0.68"/>
          <geom name="thumb_proximal_geom" class="thumb" fromto="0.004 0.005 -0.0013 0.03455 0.04253 -0.01157"
                size="0.0095"/>
          <body name="thumb_intermediate" pos="0.03455 0.04253 -0.01157" gravcomp="1">
            <joint name="thumb_intermediate" axis="0 -0.28 -0.96" range="0 0.68"/>
            <geom name="thumb_intermediate_geom" class="thumb" fromto="0 0 0 0.01016 0.01977 -0.00452"/>
            <body name="thumb_distal" pos="0.01016 0.01977 -0.00452" gravcomp="1">
              <joint name="thumb_distal" axis="0 -0.28 -0.96" range="0 0.77"/>
              <!-- distal phalanx along r = (0.448, 0.872, -0.199); its pad faces n = axis x r = (0.893, -0.430, 0.125) -->
              <geom name="thumb_distal_geom" class="thumb" material="pad" contype="20"
                    fromto="0.0018 0.0035 -0.0008 0.0085 0.01656 -0.00378"/>
              <site name="thumb_tip" pos="0.01475 0.0103 -0.00212"/>
            </body>
          </body>
        </body>
      </body>

      <!-- Fingers: proximal (MCP) joint driven, intermediate joint follows through the linkage (equality below).
           Finger frames: x along the finger, y = flexion axis, z dorsal; positive angles flex towards the palm. -->
      <body name="index_proximal" pos="0.10493 0.03227 0.00229" quat="0.99985 0 0 0.01745" gravcomp="1">
        <joint name="index_proximal" class="proximal"/>
        <geom name="index_proximal_geom" class="finger" fromto="0.002 0 0 0.030 0 -0.0024"/>
        <body name="index_intermediate" pos="0.03203 -0.001 -0.00261" gravcomp="1">
          <joint name="index_intermediate" range="0 1.84"/>
          <geom name="index_intermediate_geom" class="finger" material="pad" contype="24" fromto="0.003 0 0 0.0375 0 -0.002"/>
          <site name="index_tip" pos="0.034 0 -0.0093"/>
        </body>
      </body>

      <body name="middle_proximal" pos="0.1055 0.01295 0.00229" gravcomp="1">
        <joint name="middle_proximal" class="proximal"/>
        <geom name="middle_proximal_geom" class="finger" fromto="0.002 0 0 0.030 0 -0.0024"/>
        <body name="middle_intermediate" pos="0.03204 -0.001 -0.00242" gravcomp="1">
          <joint name="middle_intermediate" range="0 1.84"/>
          <geom name="middle_intermediate_geom" class="finger" material="pad" contype="24" fromto="0.003 0 0 0.041 0 -0.002"/>
          <site name="middle_tip" pos="0.0375 0 -0.0093"/>
        </body>
      </body>

      <body name="ring_proximal" pos="0.10531 -0.00629 0.00229" quat="0.99966 0 0 -0.02618" gravcomp="1">
        <joint name="ring_proximal" class="proximal"/>
        <geom name="ring_proximal_geom" class="finger" fromto="0.002 0 0 0.030 0 -0.0024"/>
        <body name="ring_intermediate" pos="0.03204 -0.001 -0.00242" gravcomp="1">
          <joint name="ring_intermediate" range="0 1.75"/>
          <geom name="ring_intermediate_geom" class="finger" material="pad" contype="24" fromto="0.003 0 0 0.0375 0 -0.002"/>
          <site name="ring_tip" pos="0.034 0 -0.0093"/>
        </body>
      </body>

      <body name="little_proximal" pos="0.10411 -0.02549 0.00229" quat="0.99863 0 0 -0.05233" gravcomp="1">
        <joint name="little_proximal" class="proximal"/>
        <geom name="little_proximal_geom" class="finger" fromto="0.002 0 0 0.030 0 -0.0024"/>
        <body name="little_intermediate" pos="0.03204 -0.001 -0.00242" gravcomp="1">
          <joint name="little_intermediate" range="0 1.87"/>
          <geom name="little_intermediate_geom" class="finger" material="pad" contype="24" size="0.007"
                fromto="0.003 0 0 0.0295 0 -0.002"/>
          <site name="little_tip" pos="0.0265 0 -0.0088"/>
        </body>
      </body>
    </body>
  </worldbody>

  <!-- The linkage of the real hand: intermediate = ratio * proximal (ratios of the robosuite model, which match the
       joint ranges: 1.62 * 1.13 = 1.83, 1.62 * 1.08 = 1.75, 1.62 * 1.15 = 1.86, 0.68 * 1.13 = 0.77). -->
  <equality>
    <joint name="thumb_intermediate_linkage" class="inspire" joint1="thumb_intermediate" joint2="thumb_pitch" polycoef="0 1.0 0 0 0"/>
    <joint name="thumb_distal_linkage" class="inspire" joint1="thumb_distal" joint2="thumb_pitch" polycoef="0 1.13 0 0 0"/>
    <joint name="index_linkage" class="inspire" joint1="index_intermediate" joint2="index_proximal" polycoef="0 1.13 0 0 0"/>
    <joint name="middle_linkage" class="inspire" joint1="middle_intermediate" joint2="middle_proximal" polycoef="0 1.13 0 0 0"/>
    <joint name="ring_linkage" class="inspire" joint1="ring_intermediate" joint2="ring_proximal" polycoef="0 1.08 0 0 0"/>
    <joint name="little_linkage" class="inspire" joint1="little_intermediate" joint2="little_proximal" polycoef="0 1.15 0 0 0"/>
  </equality>

  <!-- Six drives as on the real hand; each targets the angle of the joint it sits on (radians). -->
  <actuator>
    <position name="thumb_yaw_act" class="inspire" joint="thumb_yaw" ctrlrange="0 1.3"/>
    <position name="thumb_bend_act" class="inspire" joint="thumb_pitch" ctrlrange="0 0.68" kp="8" forcerange="-2 2"/>
    <position name="index_act" class="proximal" joint="index_proximal"/>
    <position name="middle_act" class="proximal" joint="middle_proximal"/>
    <position name="ring_act" class="proximal" joint="ring_proximal"/>
    <position name="little_act" class="proximal" joint="little_proximal"/>
  </actuator>
</mujoco>
