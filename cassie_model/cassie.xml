<!--
  Cassie for MuJoCo MJX, written for dass-mjx.

  Masses, inertias, joint frames, ranges, stiffnesses, damping, armature, gears and the home
  keyframe are the published Agility Robotics figures (MIT, see LICENSE_FIGURES in this folder).
  Choices of this model, made for MJX speed and measured in benchmarks/results/timestep-*.json:
    * timestep 0.002 s, Newton solver, 4 iterations (the original simulator runs at 0.0005 s);
    * only the two feet collide, with the floor, through explicit contact pairs; every other geom
      is visual. A fall is ended by the env (pelvis below 0.4 m) long before shins or pelvis touch
      the ground, and leg-leg contact is left out deliberately (variant "full" of the loader turns
      all capsules back on, for checks);
    * primitive geometry only, no mesh files.
-->
<mujoco model="cassie">
  <compiler angle="degree" eulerseq="zyx" autolimits="true"/>
  <option timestep="0.002" solver="Newton" iterations="4" ls_iterations="8" integrator="Euler">
    <flag eulerdamp="enable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" condim="1" solref="0.005 1"/>
    <equality solref="0.005 1"/>
    <default class="motor">
      <joint type="hinge"/>
    </default>
    <default class="passive">
      <joint type="hinge"/>
    </default>
    <default class="limb">
      <geom type="capsule" group="1" rgba="0.55 0.57 0.62 1"/>
    </default>
    <default class="foot">
      <geom type="capsule" group="1" rgba="0.2 0.2 0.25 1"/>
    </default>
  </default>

  <visual>
    <headlight ambient="0.4 0.4 0.4" diffuse="0.6 0.6 0.6"/>
    <global offwidth="640" offheight="480"/>
  </visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.25 0.3 0.35" rgb2="0.35 0.4 0.45" width="256" height="256"/>
    <material name="grid" texture="grid" texrepeat="8 8" reflectance="0.1"/>
  </asset>

  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="0 0 0.125" material="grid"/>
  <body name="cassie-pelvis" pos="0 0 1.1">
    <inertial mass="10.33" pos="0.05066 0.000346 0.02841" fullinertia="0.085821 0.049222 0.08626 1.276e-05 -0.00016022 -0.000414"/>
    <freejoint name="pelvis"/>
    <geom class="limb" type="ellipsoid" size="0.15 0.12 0.13" pos="0.03 0 0.03"/>
    <geom class="limb" size="0.095" fromto="-.04 0.14 .01 .02 0.14 .01"/>
    <geom class="limb" size="0.095" fromto="-.04 -.14 .01 .02 -.14 .01"/>
    <site name="imu" size="0.01" pos="0.03155 0 -0.07996"/>
    <body name="left-hip-roll" pos="0.021 0.135 0" xyaxes="0 0 -1 0 1 0">
      <inertial mass="1.82" pos="-0.01793 0.0001 -0.04428" fullinertia="0.003431 0.003793 0.002135 -6.65e-07 -0.00084 3.99e-06"/>
      <joint name="left-hip-roll" class="motor" range="-15 22.5" damping="1" armature="0.038125"/>
      <body name="left-hip-yaw" pos="0 0 -0.07" xyaxes="0 0 1 0 1 0">
        <inertial mass="1.171" pos="0 -1e-05 -0.034277" fullinertia="0.002443 0.002803 0.000842 -4e-08 2.462e-07 -2.71e-08"/>
        <joint name="left-hip-yaw" class="motor" range="-22.5 22.5" damping="1" armature="0.038125"/>
        <body name="left-hip-pitch" pos="0 0 -0.09" xyaxes="0 0 -1 1 0 0">
          <inertial mass="5.52" pos="0.05946 5e-05 -0.03581" fullinertia="0.010898 0.029714 0.030257 -0.0002669 -5.721e-05 9.17e-06"/>
          <joint name="left-hip-pitch" class="motor" range="-50 80" damping="1" armature="0.09344"/>
          <geom class="limb" size="0.08" fromto="0 0 -0.05 0.12 0 -0.05"/>
          <body name="left-achilles-rod" pos="0 0 0.045" xyaxes="0.7922 -0.60599 -0.072096 0.60349 0.79547 -0.054922">
            <inertial mass="0.1567" pos="0.24719 0 0" fullinertia="3.754e-06 0.004487 0.004488 -3.74e-08 -1.61e-08 0"/>
            <joint name="left-achilles-rod" class="passive" type="ball" damping="0.01"/>
          </body>
          <body name="left-knee" pos="0.12 0 0.0045" xyaxes="0.70711 -0.70711 0 0.70711 0.70711 0">
            <inertial mass="0.7578" pos="0.023 0.03207 -0.002181" fullinertia="0.001376 0.0010335 0.0021637 -0.00039744 -4.085e-05 -5.374e-05"/>
            <joint name="left-knee" class="motor" ref="-45" range="-164 -37" damping="1" armature="0.09344"/>
            <body name="left-knee-spring" pos="0.06068 0.08241 0">
              <inertial mass="0.186" pos="0.0836 0.0034 0" fullinertia="5.215e-05 0.00041205 0.0003669 6.87e-06 0 0"/>
            </body>
            <body name="left-shin" pos="0.06068 0.04741 0">
              <inertial mass="0.577" pos="0.18338 0.001169 0.0002123" fullinertia="0.00035939 0.014728 0.014707 -0.00020981 2.266e-05 -1.2e-07"/>
              <joint name="left-shin" class="passive" range="-20 20" stiffness="1500" damping="0.1"/>
              <geom class="limb" size="0.04" fromto="-.06 0 0 0.17 -.01 0"/>
              <geom class="limb" size="0.027" fromto="0.17 -.023 0 0.38 0 0"/>
              <geom class="limb" size="0.025" fromto="-.045 .045 0 0.43476 0 0"/>
              <body name="left-tarsus" pos="0.43476 0.02 0" xyaxes="0.52992 0.84805 0 -0.84805 0.52992 0">
                <inertial mass="0.782" pos="0.11046 -0.03058 -0.00131" fullinertia="0.00039238 0.013595 0.013674 0.00023651 -4.987e-05 -4.82e-06"/>
                <joint name="left-tarsus" class="passive" ref="58" range="50 170" damping="0.1"/>
                <geom class="limb" size="0.028" fromto=".01 -0.03059 0.00092 0.23 -0.04 0"/>
                <geom class="limb" size="0.033" fromto=".04 -0.07 0.00092 0.208 -0.04 0"/>
                <geom class="limb" size="0.02" fromto="0.208 -0.04 0 0.43 -0.04 0"/>
                <body name="left-heel-spring" pos="-0.01269 -0.03059 0.00092" xyaxes="-0.91211 0.40829 0.036948 -0.40992 -0.90952 -0.068841">
                  <inertial mass="0.126" pos="0.081 0.0022 0" fullinertia="2.959e-05 0.00022231 0.0002007 7.15e-06 -6e-07 1e-07"/>
                  <joint name="left-heel-spring" class="passive" stiffness="1250"/>
                </body>
                <body name="left-foot-crank" pos="0.058 -0.034 0.02275">
                  <inertial mass="0.1261" pos="0.00493 2e-05 -0.00215" fullinertia="2.6941e-05 4.9621e-05 6.3362e-05 -2.1e-09 -3.9623e-06 -1.09e-08"/>
                  <joint name="left-foot-crank" class="passive" range="-140 -30" damping="1"/>
                  <body name="left-plantar-rod" pos="0.055 0 -0.00791">
                    <inertial mass="0.1186" pos="0.17792 0 0" fullinertia="2.779e-06 0.001774 0.001775 -2.34e-08 -8.1e-09 0"/>
                    <joint name="left-plantar-rod" class="passive"/>
                  </body>
                </body>
                <body name="left-foot" pos="0.408 -0.04 0">
                  <inertial mass="0.1498" pos="0.00474 0.02748 -0.00014" fullinertia="0.00017388 0.00016793 0.00033261 0.00011814 1.36e-06 -4e-07"/>
                  <joint name="left-foot" class="motor" range="-140 -30" damping="1" armature="0.01225"/>
                  <geom name="left-foot" class="foot" size="0.02" fromto="-0.052821 0.092622 0 0.069746 -0.010224 0"/>
                  <site name="left-foot" pos="0.0085 0.0412 0" size="0.01"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
    <body name="right-hip-roll" pos="0.021 -0.135 0" xyaxes="0 0 -1 0 1 0">
      <inertial mass="1.82" pos="-0.01793 0.0001 -0.04428" fullinertia="0.003431 0.003793 0.002135 6.65e-07 -0.00084 -3.99e-06"/>
      <joint name="right-hip-roll" class="motor" range="-22.5 15" damping="1" armature="0.038125"/>
      <body name="right-hip-yaw" pos="0 0 -0.07" xyaxes="0 0 1 0 1 0">
        <inertial mass="1.171" pos="0 1e-05 -0.034277" fullinertia="0.002443 0.002803 0.000842 4e-08 2.462e-07 2.71e-08"/>
        <joint name="right-hip-yaw" class="motor" range="-22.5 22.5" damping="1" armature="0.038125"/>
        <body name="right-hip-pitch" pos="0 0 -0.09" xyaxes="0 0 -1 1 0 0">
          <inertial mass="5.52" pos="0.05946 5e-05 0.03581" fullinertia="0.010898 0.029714 0.030257 -0.0002669 5.721e-05 -9.17e-06"/>
          <joint name="right-hip-pitch" class="motor" range="-50 80" damping="1" armature="0.09344"/>
          <geom class="limb" size="0.08" fromto="0 0 0.05 0.12 0 0.05"/>
          <body name="right-achilles-rod" pos="0 0 -0.045" xyaxes="0.7922 -0.60599 0.072096 0.60349 0.79547 0.054922">
            <inertial mass="0.1567" pos="0.24719 0 0" fullinertia="3.754e-06 0.004487 0.004488 -3.74e-08 1.61e-08 0"/>
            <joint name="right-achilles-rod" class="passive" type="ball" damping="0.01"/>
          </body>
          <body name="right-knee" pos="0.12 0 -0.0045" xyaxes="0.70711 -0.70711 0 0.70711 0.70711 0">
            <inertial mass="0.7578" pos="0.023 0.03207 0.002181" fullinertia="0.001376 0.0010335 0.0021637 -0.00039744 4.085e-05 5.374e-05"/>
            <joint name="right-knee" class="motor" ref="-45" range="-164 -37" damping="1" armature="0.09344"/>
            <body name="right-knee-spring" pos="0.06068 0.08241 0">
              <inertial mass="0.186" pos="0.0836 0.0034 0" fullinertia="5.215e-05 0.00041205 0.0003669 6.87e-06 0 0"/>
            </body>
            <body name="right-shin" pos="0.06068 0.04741 0">
              <inertial mass="0.577" pos="0.18338 0.001169 -0.0002123" fullinertia="0.00035939 0.014728 0.014707 -0.00020981 -2.266e-05 1.2e-07"/>
              <joint name="right-shin" class="passive" range="-20 20" stiffness="1500" damping="0.1"/>
              <geom class="limb" size="0.04" fromto="-.06 0 0 0.17 -.01 0"/>
              <geom class="limb" size="0.027" fromto="0.17 -.023 0 0.38 0 0"/>
              <geom class="limb" size="0.025" fromto="-.045 .045 0 0.43476 0 0"/>
              <body name="right-tarsus" pos="0.43476 0.02 0" xyaxes="0.52992 0.84805 0 -0.84805 0.52992 0">
                <inertial mass="0.782" pos="0.11046 -0.03058 0.00131" fullinertia="0.00039238 0.013595 0.013674 0.00023651 4.987e-05 4.82e-06"/>
                <joint name="right-tarsus" class="passive" ref="58" range="50 170" damping="0.1"/>
                <geom class="limb" size="0.028" fromto=".01 -0.03059 0.00092 0.23 -0.04 0"/>
                <geom class="limb" size="0.033" fromto=".04 -0.07 0.00092 0.208 -0.04 0"/>
                <geom class="limb" size="0.02" fromto="0.208 -0.04 0 0.43 -0.04 0"/>
                <body name="right-heel-spring" pos="-0.01269 -0.03059 -0.00092" xyaxes="-0.91211 0.40829 -0.036948 -0.40992 -0.90952 0.068841">
                  <inertial mass="0.126" pos="0.081 0.0022 0" fullinertia="2.959e-05 0.00022231 0.0002007 7.15e-06 6e-07 -1e-07"/>
                  <joint name="right-heel-spring" class="passive" stiffness="1250"/>
                </body>
                <body name="right-foot-crank" pos="0.058 -0.034 -0.02275">
                  <inertial mass="0.1261" pos="0.00493 2e-05 0.00215" fullinertia="2.6941e-05 4.9621e-05 6.3362e-05 -2.1e-09 3.9623e-06 1.09e-08"/>
                  <joint name="right-foot-crank" class="passive" range="-140 -30" damping="1"/>
                  <body name="right-plantar-rod" pos="0.055 0 0.00791">
                    <inertial mass="0.1186" pos="0.17792 0 0" fullinertia="2.779e-06 0.001774 0.001775 -2.34e-08 8.1e-09 0"/>
                    <joint name="right-plantar-rod" class="passive"/>
                  </body>
                </body>
                <body name="right-foot" pos="0.408 -0.04 0">
                  <inertial mass="0.1498" pos="0.00474 0.02748 0.00014" fullinertia="0.00017388 0.00016793 0.00033261 0.00011814 -1.36e-06 4e-07"/>
                  <joint name="right-foot" class="motor" range="-140 -30" damping="1" armature="0.01225"/>
                  <geom name="right-foot" class="foot" size="0.02" fromto="-0.052821 0.092622 0 0.069746 -0.010224 0"/>
                  <site name="right-foot" pos="0.0085 0.0412 0" size="0.01"/>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </body>  </worldbody>

  <contact>
    <pair geom1="left-foot" geom2="floor" condim="3" friction="1 1"/>
    <pair geom1="right-foot" geom2="floor" condim="3" friction="1 1"/>
  </contact>

  <!-- Each leg has two closed loops: plantar rod to foot, achilles rod to heel spring. -->
  <equality>
    <connect body1="left-plantar-rod"   body2="left-foot"         anchor="0.35012 0 0"/>
    <connect body1="left-achilles-rod"  body2="left-heel-spring"  anchor="0.5012 0 0"/>
    <connect body1="right-plantar-rod"  body2="right-foot"        anchor="0.35012 0 0"/>
    <connect body1="right-achilles-rod" body2="right-heel-spring" anchor="0.5012 0 0"/>
  </equality>

  <!-- ctrl is motor-side torque (Nm); the gear maps it to the joint. user = no-load speed (rpm). -->
  <actuator>
    <motor name="left-hip-roll"   joint="left-hip-roll"   gear="25" ctrlrange="-4.5 4.5"   user="2900"/>
    <motor name="left-hip-yaw"    joint="left-hip-yaw"    gear="25" ctrlrange="-4.5 4.5"   user="2900"/>
    <motor name="left-hip-pitch"  joint="left-hip-pitch"  gear="16" ctrlrange="-12.2 12.2" user="1300"/>
    <motor name="left-knee"       joint="left-knee"       gear="16" ctrlrange="-12.2 12.2" user="1300"/>
    <motor name="left-foot"       joint="left-foot"       gear="50" ctrlrange="-0.9 0.9"   user="5500"/>
    <motor name="right-hip-roll"  joint="right-hip-roll"  gear="25" ctrlrange="-4.5 4.5"   user="2900"/>
    <motor name="right-hip-yaw"   joint="right-hip-yaw"   gear="25" ctrlrange="-4.5 4.5"   user="2900"/>
    <motor name="right-hip-pitch" joint="right-hip-pitch" gear="16" ctrlrange="-12.2 12.2" user="1300"/>
    <motor name="right-knee"      joint="right-knee"      gear="16" ctrlrange="-12.2 12.2" user="1300"/>
    <motor name="right-foot"      joint="right-foot"      gear="50" ctrlrange="-0.9 0.9"   user="5500"/>
  </actuator>

  <!-- The sensors the robot has, all at the imu site; the env reads the same quantities from state. -->
  <sensor>
    <framequat     name="imu-orientation"  objtype="site" objname="imu"/>
    <gyro          name="imu-gyro"         site="imu"/>
    <accelerometer name="imu-accelerometer" site="imu"/>
  </sensor>

  <keyframe>
    <key name="home" qpos="0 0 1.0059301 1 0 0 0 0.00449956 0 0.497301 0.97861 -0.0164104 0.0177766
        -0.204298 -1.1997 0 1.42671 -2.25907e-06 -1.52439 1.50645 -1.59681 -0.00449956 0 0.497301
        0.97874 0.0038687 -0.0151572 -0.204509 -1.1997 0 1.42671 0 -1.52439 1.50645 -1.59681"/>
  </keyframe>
</mujoco>
