<!--
  Shadow Dexterous Hand E (right hand), written for UFG Studio from public kinematic facts.

  Frames: every body's frame has the palm convention's axes at q = 0:
    x = distal (along the middle finger), z = out of the back of the hand (dorsal), y = z x x (towards the thumb).
  hand.toml's [palm] frame is K2J's construction on the wrist and MCP points, turned 24.7 deg about z from these
  axes (site palm_centre). The body "rh_palm" has its origin on the WRJ1 axis, as on the real hand. Joint axes are written in that frame, so
  a positive angle means what it means on the real hand (Shadow convention: J3/J2/J1 > 0 flex, J4 > 0 moves the
  finger towards the little-finger side for FF and MF and towards the thumb side for RF and LF, LFJ5 > 0 cups the
  palm, THJ5 rotates the thumb base, THJ4 lifts the thumb out of the palm plane, THJ1/THJ2 flex the thumb tip).
  Metres, radians.

  Kinematics (joint origins, axes, ranges) follow the Shadow Hand E datasheet as published in the MuJoCo Menagerie
  model and Shadow's URDF (see assets/hands/README.md). Geometry is ours: capsules, spheres and boxes.
  24 hinge joints, 20 position actuators. The distal joint J1 and middle joint J2 of FF/MF/RF/LF are driven together
  as on the real hand: one fixed tendon J0 = J1 + J2 carries the actuator, and a joint equality J1 = J2 shares the
  motion evenly (the real hand does this with a spring; under contact the soft equality lets J1 and J2 differ a bit).

  Contact bits (contype / conaffinity):
    objects / world: 1 / 1 (MuJoCo default)    palm, wrist, forearm: 2 / 17    fingers: 8 / 1    thumb: 4 / 9
    distal phalanges (pads): fingers 24 / 1, thumb 20 / 9
  so every hand geom touches objects, the thumb touches the four fingers, the pads touch the palm (a fist closes on
  the palm, not through it), nothing else in the hand self-collides (neighbouring links would jam).
-->
<mujoco model="shadow">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast"/>
  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.7 0.7 0.7" specular="0.1 0.1 0.1"/>
  </visual>

  <default>
    <default class="shadow">
      <joint type="hinge" axis="0 1 0" damping="0.1" armature="0.001" frictionloss="0.002"/>
      <geom type="capsule" density="1100" friction="1 0.005 0.0001" condim="4" solref="0.004 1"
            solimp="0.95 0.99 0.001" material="finger"/>
      <position kp="2" forcerange="-2 2"/>
      <equality solref="0.01 1" solimp="0.95 0.99 0.001"/>
      <site type="sphere" size="0.003" rgba="1 0.3 0.1 1" group="4"/>
      <default class="palm">
        <geom type="box" contype="2" conaffinity="17" material="palm"/>
      </default>
      <default class="finger">
        <geom size="0.009" contype="8" conaffinity="1"/>
      </default>
      <default class="thumb">
        <geom size="0.0095" contype="4" conaffinity="9"/>
      </default>
      <default class="visual">
        <geom contype="0" conaffinity="0" material="joint"/>
      </default>
      <default class="wrist">
        <joint damping="0.5" armature="0.005"/>
      </default>
      <default class="knuckle">
        <joint axis="0 0 -1" range="-0.349066 0.349066"/>
        <position ctrlrange="-0.349066 0.349066"/>
      </default>
      <default class="proximal">
        <joint range="-0.261799 1.5708"/>
        <position ctrlrange="-0.261799 1.5708"/>
      </default>
      <default class="middle_distal">
        <joint range="0 1.5708"/>
      </default>
      <default class="coupled_J0">
        <!-- target of J0 = J1 + J2 -->
        <position ctrlrange="0 3.1416"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="palm" rgba="0.25 0.27 0.32 1"/>
    <material name="finger" rgba="0.55 0.56 0.6 1"/>
    <material name="pad" rgba="0.85 0.85 0.88 1"/>
    <material name="joint" rgba="0.7 0.6 0.3 1"/>
  </asset>

  <worldbody>
    <body name="rh_forearm" childclass="shadow" gravcomp="1">
      <!-- a short stub of the forearm housing, enough to show where the arm is and to keep objects out of it -->
      <geom name="rh_forearm_geom" class="palm" type="capsule" fromto="-0.13 0 0 -0.07 0 0" size="0.032"/>
      <body name="rh_wrist" pos="-0.034 0 0" gravcomp="1">
        <joint name="rh_WRJ2" class="wrist" axis="0 0 1" range="-0.523599 0.174533"/>
        <geom name="rh_wrist_geom" class="palm" type="capsule" fromto="0 -0.016 0 0 0.016 0" size="0.0135"/>
        <geom name="rh_wrist_link_geom" class="palm" type="capsule" fromto="-0.036 0 0 -0.008 0 0" size="0.014"/>
        <body name="rh_palm" pos="0.034 0 0" gravcomp="1">
          <joint name="rh_WRJ1" class="wrist" axis="0 1 0" range="-0.698132 0.488692"/>
          <geom name="rh_palm_geom" class="palm" pos="0.044 0.010 -0.0005" size="0.044 0.032 0.0115" mass="0.3"/>
          <geom name="rh_palm_ulnar_geom" class="palm" pos="0.010 -0.032 -0.0005" size="0.010 0.010 0.0115"/>
          <site name="palm_centre" pos="0.0751 0 0" quat="0.976833 0 0 0.214005" size="0.004" rgba="0.1 0.6 1 1"/>

          <body name="rh_ffknuckle" pos="0.095 0.033 0" gravcomp="1">
            <joint name="rh_FFJ4" class="knuckle" axis="0 0 -1"/>
            <geom name="rh_ffknuckle_geom" class="visual" type="sphere" size="0.009" mass="0.008"/>
            <body name="rh_ffproximal" gravcomp="1">
              <joint name="rh_FFJ3" class="proximal"/>
              <geom name="rh_ffproximal_geom" class="finger" fromto="0.006 0 0 0.039 0 0"/>
              <body name="rh_ffmiddle" pos="0.045 0 0" gravcomp="1">
                <joint name="rh_FFJ2" class="middle_distal"/>
                <geom name="rh_ffmiddle_geom" class="finger" fromto="0.004 0 0 0.021 0 0"/>
                <body name="rh_ffdistal" pos="0.025 0 0" gravcomp="1">
                  <joint name="rh_FFJ1" class="middle_distal"/>
                  <geom name="rh_ffdistal_geom" class="finger" material="pad" contype="24" size="0.0085" fromto="0.004 0 0 0.0235 0 -0.001"/>
                  <site name="ff_tip" pos="0.022 0 -0.0093"/>
                </body>
              </body>
            </body>
          </body>

          <body name="rh_mfknuckle" pos="0.099 0.011 0" gravcomp="1">
            <joint name="rh_MFJ4" class="knuckle" axis="0 0 -1"/>
            <geom name="rh_mfknuckle_geom" class="visual" type="sphere" size="0.009" mass="0.008"/>
            <body name="rh_mfproximal" gravcomp="1">
              <joint name="rh_MFJ3" class="proximal"/>
              <geom name="rh_mfproximal_geom" class="finger" fromto="0.006 0 0 0.039 0 0"/>
              <body name="rh_mfmiddle" pos="0.045 0 0" gravcomp="1">
                <joint name="rh_MFJ2" class="middle_distal"/>
                <geom name="rh_mfmiddle_geom" class="finger" fromto="0.004 0 0 0.021 0 0"/>
                <body name="rh_mfdistal" pos="0.025 0 0" gravcomp="1">
                  <joint name="rh_MFJ1" class="middle_distal"/>
                  <geom name="rh_mfdistal_geom" class="finger" material="pad" contype="24" size="0.0085" fromto="0.004 0 0 0.0235 0 -0.001"/>
                  <site name="mf_tip" pos="0.022 0 -0.0093"/>
                </body>
              </body>
            </body>
          </body>

          <body name="rh_rfknuckle" pos="0.095 -0.011 0" gravcomp="1">
            <joint name="rh_RFJ4" class="knuckle" axis="0 0 1"/>
            <geom name="rh_rfknuckle_geom" class="visual" type="sphere" size="0.009" mass="0.008"/>
            <body name="rh_rfproximal" gravcomp="1">
              <joint name="rh_RFJ3" class="proximal"/>
              <geom name="rh_rfproximal_geom" class="finger" fromto="0.006 0 0 0.039 0 0"/>
              <body name="rh_rfmiddle" pos="0.045 0 0" gravcomp="1">
                <joint name="rh_RFJ2" class="middle_distal"/>
                <geom name="rh_rfmiddle_geom" class="finger" fromto="0.004 0 0 0.021 0 0"/>
                <body name="rh_rfdistal" pos="0.025 0 0" gravcomp="1">
                  <joint name="rh_RFJ1" class="middle_distal"/>
                  <geom name="rh_rfdistal_geom" class="finger" material="pad" contype="24" size="0.0085" fromto="0.004 0 0 0.0235 0 -0.001"/>
                  <site name="rf_tip" pos="0.022 0 -0.0093"/>
                </body>
              </body>
            </body>
          </body>

          <!-- little finger: the metacarpal joint LFJ5 (oblique axis) cups the palm before the usual four joints -->
          <body name="rh_lfmetacarpal" pos="0.02071 -0.033 0" gravcomp="1">
            <joint name="rh_LFJ5" axis="0.819152 0.573576 0" range="0 0.785398"/>
            <geom name="rh_lfmetacarpal_geom" class="palm" pos="0.033 0.002 -0.0005" size="0.025 0.011 0.0115"/>
            <body name="rh_lfknuckle" pos="0.06579 0 0" gravcomp="1">
              <joint name="rh_LFJ4" class="knuckle" axis="0 0 1"/>
              <geom name="rh_lfknuckle_geom" class="visual" type="sphere" size="0.009" mass="0.008"/>
              <body name="rh_lfproximal" gravcomp="1">
                <joint name="rh_LFJ3" class="proximal"/>
                <geom name="rh_lfproximal_geom" class="finger" fromto="0.006 0 0 0.039 0 0"/>
                <body name="rh_lfmiddle" pos="0.045 0 0" gravcomp="1">
                  <joint name="rh_LFJ2" class="middle_distal"/>
                  <geom name="rh_lfmiddle_geom" class="finger" fromto="0.004 0 0 0.021 0 0"/>
                  <body name="rh_lfdistal" pos="0.025 0 0" gravcomp="1">
                    <joint name="rh_LFJ1" class="middle_distal"/>
                    <geom name="rh_lfdistal_geom" class="finger" material="pad" contype="24" size="0.0085" fromto="0.004 0 0 0.0235 0 -0.001"/>
                    <site name="lf_tip" pos="0.022 0 -0.0093"/>
                  </body>
                </body>
              </body>
            </body>
          </body>

          <!-- thumb: THJ5 (base rotation) and THJ4 at the base, THJ3 and THJ2 at the hub, THJ1 at the distal joint.
               Thumb direction at q = 0: d = (0.7071, 0.7071, 0) in the palm plane; its pad faces (0.7071, -0.7071, 0). -->
          <body name="rh_thbase" pos="0.029 0.034 -0.0086" gravcomp="1">
            <joint name="rh_THJ5" axis="-0.707107 -0.707107 0" range="-1.047198 1.047198"/>
            <geom name="rh_thbase_geom" class="visual" type="sphere" size="0.011" mass="0.01"/>
            <body name="rh_thproximal" gravcomp="1">
              <joint name="rh_THJ4" axis="-0.707107 0.707107 0" range="0 1.22173"/>
              <geom name="rh_thproximal_geom" class="thumb" size="0.0105" fromto="0.00424 0.00424 0 0.02404 0.02404 0"/>
              <body name="rh_thhub" pos="0.02687 0.02687 0" gravcomp="1">
                <joint name="rh_THJ3" axis="-0.707107 0.707107 0" range="-0.20944 0.20944"/>
                <geom name="rh_thhub_geom" class="visual" type="sphere" size="0.01" mass="0.005"/>
                <body name="rh_thmiddle" gravcomp="1">
                  <joint name="rh_THJ2" axis="0 0 -1" range="-0.698132 0.698132"/>
                  <geom name="rh_thmiddle_geom" class="thumb" fromto="0.00212 0.00212 0 0.0205 0.0205 0"/>
                  <body name="rh_thdistal" pos="0.022627 0.022627 0" gravcomp="1">
                    <joint name="rh_THJ1" axis="0 0 -1" range="-0.261799 1.5708"/>
                    <geom name="rh_thdistal_geom" class="thumb" material="pad" contype="20" fromto="0.00283 0.00283 0 0.0198 0.0198 0"/>
                    <site name="th_tip" pos="0.0251 0.01167 0"/>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>

  <tendon>
    <fixed name="rh_FFJ0" class="shadow">
      <joint joint="rh_FFJ2" coef="1"/>
      <joint joint="rh_FFJ1" coef="1"/>
    </fixed>
    <fixed name="rh_MFJ0" class="shadow">
      <joint joint="rh_MFJ2" coef="1"/>
      <joint joint="rh_MFJ1" coef="1"/>
    </fixed>
    <fixed name="rh_RFJ0" class="shadow">
      <joint joint="rh_RFJ2" coef="1"/>
      <joint joint="rh_RFJ1" coef="1"/>
    </fixed>
    <fixed name="rh_LFJ0" class="shadow">
      <joint joint="rh_LFJ2" coef="1"/>
      <joint joint="rh_LFJ1" coef="1"/>
    </fixed>
  </tendon>

  <!-- J1 follows J2 one to one, so a J0 target t puts J1 = J2 = t / 2 (coupling column 0.5, 0.5 in hand.toml). -->
  <equality>
    <joint name="rh_FFJ1_follows_J2" class="shadow" joint1="rh_FFJ1" joint2="rh_FFJ2" polycoef="0 1 0 0 0"/>
    <joint name="rh_MFJ1_follows_J2" class="shadow" joint1="rh_MFJ1" joint2="rh_MFJ2" polycoef="0 1 0 0 0"/>
    <joint name="rh_RFJ1_follows_J2" class="shadow" joint1="rh_RFJ1" joint2="rh_RFJ2" polycoef="0 1 0 0 0"/>
    <joint name="rh_LFJ1_follows_J2" class="shadow" joint1="rh_LFJ1" joint2="rh_LFJ2" polycoef="0 1 0 0 0"/>
  </equality>

  <!-- 20 drives, each a position servo on its joint (radians) or on its J0 tendon (J1 + J2, radians). -->
  <actuator>
    <position name="rh_A_WRJ2" class="shadow" joint="rh_WRJ2" ctrlrange="-0.523599 0.174533" kp="10" forcerange="-10 10"/>
    <position name="rh_A_WRJ1" class="shadow" joint="rh_WRJ1" ctrlrange="-0.698132 0.488692" kp="8" forcerange="-5 5"/>
    <position name="rh_A_FFJ4" class="knuckle" joint="rh_FFJ4"/>
    <position name="rh_A_FFJ3" class="proximal" joint="rh_FFJ3"/>
    <position name="rh_A_FFJ0" class="coupled_J0" tendon="rh_FFJ0"/>
    <position name="rh_A_MFJ4" class="knuckle" joint="rh_MFJ4"/>
    <position name="rh_A_MFJ3" class="proximal" joint="rh_MFJ3"/>
    <position name="rh_A_MFJ0" class="coupled_J0" tendon="rh_MFJ0"/>
    <position name="rh_A_RFJ4" class="knuckle" joint="rh_RFJ4"/>
    <position name="rh_A_RFJ3" class="proximal" joint="rh_RFJ3"/>
    <position name="rh_A_RFJ0" class="coupled_J0" tendon="rh_RFJ0"/>
    <position name="rh_A_LFJ5" class="shadow" joint="rh_LFJ5" ctrlrange="0 0.785398"/>
    <position name="rh_A_LFJ4" class="knuckle" joint="rh_LFJ4"/>
    <position name="rh_A_LFJ3" class="proximal" joint="rh_LFJ3"/>
    <position name="rh_A_LFJ0" class="coupled_J0" tendon="rh_LFJ0"/>
    <position name="rh_A_THJ5" class="shadow" joint="rh_THJ5" ctrlrange="-1.047198 1.047198" forcerange="-3 3"/>
    <position name="rh_A_THJ4" class="shadow" joint="rh_THJ4" ctrlrange="0 1.22173"/>
    <position name="rh_A_THJ3" class="shadow" joint="rh_THJ3" ctrlrange="-0.20944 0.20944" kp="1"/>
    <position name="rh_A_THJ2" class="shadow" joint="rh_THJ2" ctrlrange="-0.698132 0.698132"/>
    <position name="rh_A_THJ1" class="shadow" joint="rh_THJ1" ctrlrange="-0.261799 1.5708"/>
  </actuator>
</mujoco>
