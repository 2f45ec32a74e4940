<!-- ewrehab elbow-wrist rehabilitation robot with the patient's forearm and hand in a compliant cuff.

Structure only: ewrehab.plant.mujoco_arm.build_mjmodel overwrites every numeric value below
(masses, inertias, lengths, friction, limits, cuff, actuators, timestep) from PlantParams, so
the values here are the PlantParams defaults for reading and viewing the file on its own.

Frames follow ewrehab.sensing.force_torque: the elbow axis is X of {O} (world) through O; the
platform P sits at Rx(alpha) [0, 0, h]; wrist about Y of {P}; radioulnar about Z of {P} (the
forearm axis); the sensor frame is Rz(theta) about that axis with its origin P' at
Rz(theta) [0, n, m] from P. +Z of {O} is up: the forearm is horizontal at alpha = -90 deg.

Two parallel chains hang from the world on the same three axes: the robot (r_*, actuated,
friction, mechanical limits) and the human arm (h_*, passive joint stiffness and damping,
driven by muscle torques through qfrc_applied). The cuff (airbags) is one fixed tendon per
joint, length q_human - q_robot, with stiffness and damping: a joint-space spring-damper. SI units.
-->
<mujoco model="ewrehab_arm">
  <compiler angle="radian" autolimits="true" inertiafromgeom="false"/>
  <option timestep="0.0005" integrator="implicitfast" gravity="0 0 -9.81">
    <flag contact="disable"/>
  </option>

  <default>
    <geom contype="0" conaffinity="0" density="0"/>
    <joint solreffriction="0.001 1" solimpfriction="0.9999 0.9999 0.001 0.5 2" solreflimit="0.005 1"/>
  </default>

  <worldbody>
    <!-- robot -->
    <body name="r_forearm">
      <joint name="elbow" type="hinge" axis="1 0 0" range="-1.7453292519943295 0" damping="0.3" frictionloss="0.4" armature="0.12"/>
      <inertial pos="0 0 0.13" mass="2.0" diaginertia="0.015 0.015 0.003"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.25" size="0.03" rgba="0.6 0.6 0.7 0.4"/>
      <body name="r_platform" pos="0 0 0.25">
        <joint name="wrist" type="hinge" axis="0 1 0" range="-0.6108652381980153 0.6108652381980153" damping="0.05" frictionloss="0.15" armature="0.0075"/>
        <inertial pos="0 0 0.01" mass="0.6" diaginertia="0.0012 0.0012 0.0015"/>
        <geom type="cylinder" fromto="0 0 -0.01 0 0 0.03" size="0.05" rgba="0.6 0.6 0.7 0.4"/>
        <body name="r_ring">
          <joint name="radioulnar" type="hinge" axis="0 0 1" range="-1.4835298641951802 1.4835298641951802" damping="0.05" frictionloss="0.15" armature="0.0075"/>
          <inertial pos="0 0 0.04" mass="0.4" diaginertia="0.0006 0.0006 0.0008"/>
          <geom type="cylinder" fromto="0 0 0.03 0 0 0.05" size="0.045" rgba="0.5 0.5 0.6 0.4"/>
          <!-- handle on the force sensor: its frame is the sensor frame {P'} -->
          <body name="handle" pos="-0.005656854249492381 0.005656854249492381 0.075" quat="0.9238795325112867 0 0 0.3826834323650898">
            <inertial pos="0 0 0" mass="0.15" diaginertia="0.0001 0.0001 0.0001"/>
            <site name="sensor" size="0.008"/>
            <geom type="capsule" fromto="0 0 0 0 0 0.06" size="0.015" rgba="0.9 0.5 0.2 0.6"/>
          </body>
        </body>
      </body>
    </body>

    <!-- patient's forearm and hand, same axes; the hand body carries the wrist and the
         radioulnar joints (applied in that order, as Ry(beta) Rz(gamma) on the robot) -->
    <body name="h_forearm">
      <joint name="h_elbow" type="hinge" axis="1 0 0" stiffness="2.0" springref="-1.2217304763960306" damping="0.2"/>
      <inertial pos="0 0 0.11" mass="1.12" diaginertia="0.0216 0.0216 0.0012"/>
      <geom type="capsule" fromto="0 0 0.02 0 0 0.24" size="0.035" rgba="0.9 0.75 0.65 0.5"/>
      <body name="h_hand" pos="0 0 0.25">
        <joint name="h_wrist" type="hinge" axis="0 1 0" stiffness="1.0" damping="0.02"/>
        <joint name="h_radioulnar" type="hinge" axis="0 0 1" stiffness="0.5" damping="0.02"/>
        <inertial pos="0 0 0.06" mass="0.42" diaginertia="0.001488 0.001488 0.0018"/>
        <geom type="box" pos="0 0 0.07" size="0.04 0.015 0.05" rgba="0.9 0.75 0.65 0.5"/>
      </body>
    </body>
  </worldbody>

  <tendon>
    <fixed name="cuff_elbow" stiffness="80" damping="1.0" springlength="0">
      <joint joint="h_elbow" coef="1"/>
      <joint joint="elbow" coef="-1"/>
    </fixed>
    <fixed name="cuff_wrist" stiffness="6" damping="0.05" springlength="0">
      <joint joint="h_wrist" coef="1"/>
      <joint joint="wrist" coef="-1"/>
    </fixed>
    <fixed name="cuff_radioulnar" stiffness="4" damping="0.035" springlength="0">
      <joint joint="h_radioulnar" coef="1"/>
      <joint joint="radioulnar" coef="-1"/>
    </fixed>
  </tendon>

  <actuator>
    <motor name="m_elbow" joint="elbow" gear="1" ctrlrange="-30 30" forcerange="-30 30"/>
    <motor name="m_wrist" joint="wrist" gear="1" ctrlrange="-8 8" forcerange="-8 8"/>
    <motor name="m_radioulnar" joint="radioulnar" gear="1" ctrlrange="-8 8" forcerange="-8 8"/>
  </actuator>
</mujoco>
