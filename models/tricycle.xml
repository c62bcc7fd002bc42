<mujoco model="tricycle">
  <!--
    Car-like robot of type (1,1) from the paper "Motion Coordination of Groups of Car-like Robots"
    (section 2.1): two rear wheels on a fixed axle and one steered, driven front wheel. Paper
    defaults: l1 = 1.5 m (half the rear track), l3 = 3.0 m (wheelbase), e = 0.5 m (control point
    alpha ahead of the front wheel), r = 0.35 m.
    carform_mj.world.robot_spec() loads this file and edits the geometry for other VehicleParams;
    numbers that depend on l1, l3, e or r are marked [l1], [l3], [e], [r] in the comments.

    Frame: the chassis frame origin is the rear-axle midpoint (the paper's (x, y)), x forward,
    y left, z up, at wheel-centre height, so the chassis body sits at z = r above the floor.
    This file holds only the robot; models/arena.xml is the arena, and scene_tricycle.xml puts the
    two together for the viewer. Units: SI, angles in radians.
  -->
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="tricycle">
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0"/>
        <default class="tyre">
          <geom type="cylinder" zaxis="0 1 0" material="tyre"/>
        </default>
      </default>
      <default class="collision">
        <geom group="3"/>
        <!--
          Collision bits: 1 = world (floor, MuJoCo's default), 2 = chassis. A chassis (type 2) touches
          the world and other chassis (affinity 1|2); a wheel (type 0, affinity 1) touches only the
          world. So no wheel ever touches a chassis, its own or another car's, for any number of cars.
        -->
        <default class="chassis">
          <geom type="box" contype="2" conaffinity="3" condim="3" friction="0.5 0.005 0.0001"/>
        </default>
        <!--
          A sphere gives one contact point under the wheel centre: the rolling radius is r, and
          steering meets no scrub torque. priority 1: the tyre's friction and solref govern its
          contact with the floor. condim 3: sliding friction only (friction[1:] are unused).
          The slip tyre ([physics] tyre = "slip", carform_mj/tyres.py) sets condim 1 here: the
          contact carries the normal load only, and a Dugoff tyre force is applied at it every step,
          cornering stiffness mu C_S Fz with C_S = 20.89 /rad and mu = friction (commonroad
          vehicle1: 21.92 / 1.0489, 1.0489), relaxation length 0.1 m (README, "Slip tyre").
        -->
        <default class="wheel">
          <geom type="sphere" contype="0" conaffinity="1" condim="3" priority="1" friction="1 0.005 0.0001"
            solref="0.01 1"/>
        </default>
      </default>
      <!-- Rolling hinge about the wheel axle (y); armature: reflected rotor inertia of the hub motor. -->
      <default class="drive">
        <joint type="hinge" axis="0 1 0" armature="0.1" damping="0.1"/>
        <!-- ctrlrange: wheel-speed limit [rad/s]; forcerange: wheel-torque limit [N m]. -->
        <velocity kv="500" ctrlrange="-40 40" forcerange="-400 400"/>
      </default>
      <!--
        Steering hinge about z; its stop is the fork's mechanical range, +-60 deg (README,
        "Steering limit"). kp, kv: critically damped, 20 rad/s on the 1.5 kg m^2 steering inertia.
      -->
      <default class="steer">
        <!--
          Steering stop (robot_spec sets the range to +-b* when the scenario has a limit): solreflimit
          5 ms (MuJoCo's default 20 ms; >= 2 timesteps stays stable) and solimplimit 0.99-0.999 make
          it stiff, so a wheel swung into it overshoots b* by at most ~1.5 mrad, for a few samples
          (paper Sim 2: 4 of 25 001 samples above 0.1 mrad).
        -->
        <joint type="hinge" axis="0 0 1" armature="0.5" solreflimit="0.005 1" solimplimit="0.99 0.999 0.001"/>
        <position kp="600" kv="60" forcerange="-300 300"/>
      </default>
    </default>
  </default>

  <asset>
    <material name="paint" rgba="0.85 0.45 0.1 1"/>
    <material name="metal" rgba="0.35 0.36 0.4 1"/>
    <material name="tyre" rgba="0.1 0.1 0.1 1"/>
    <material name="marker" rgba="0.9 0.1 0.1 1"/>
  </asset>

  <worldbody>
    <!-- [r] z = r: wheels touch the floor. -->
    <body name="chassis" pos="0 0 0.35" childclass="tricycle">
      <!--
        The free joint lets the world builder place the car. A dm_control entity strips it (delete
        this element, or mjcf_model.find('joint', 'root').remove()) and attaches the car to its arena
        with the attachment frame's own free joint.
      -->
      <freejoint name="root"/>
      <!-- 360 kg as a uniform box filling the collision envelope below. [l1 l3 r] -->
      <inertial pos="1.5 0 0.25" mass="360" diaginertia="351 504.3 806.7"/>
      <!--
        Collision envelope: encloses the wheels (which collide with the floor only) with 0.15 m to
        spare, from 0.15 m above the floor to 0.35 m above the wheel tops. [l1 l3 r]
      -->
      <geom name="chassis_collision" class="chassis" pos="1.5 0 0.25" size="2 1.65 0.45"/>
      <geom name="rear_axle" class="visual" type="box" size="0.05 1.5 0.05" material="metal"/>
      <geom name="deck" class="visual" type="box" pos="0.2 0 0.5" size="0.7 1.3 0.1" material="paint"/>
      <geom name="spine" class="visual" type="box" pos="1.5 0 0.5" size="1.5 0.12 0.06" material="paint"/>
      <geom name="steer_head" class="visual" type="cylinder" pos="3 0 0.5" size="0.14 0.1" material="metal"/>

      <!-- Wheels: 24 kg solid cylinders, radius r, width 0.2 m; y = +-l1. [l1 r] -->
      <body name="rear_left_wheel" pos="0 1.5 0">
        <inertial pos="0 0 0" mass="24" diaginertia="0.815 1.47 0.815"/>
        <joint name="rear_left_roll" class="drive"/>
        <geom name="rear_left_tyre" class="tyre" size="0.35 0.1"/>
        <geom name="rear_left_contact" class="wheel" size="0.35"/>
      </body>
      <body name="rear_right_wheel" pos="0 -1.5 0">
        <inertial pos="0 0 0" mass="24" diaginertia="0.815 1.47 0.815"/>
        <joint name="rear_right_roll" class="drive"/>
        <geom name="rear_right_tyre" class="tyre" size="0.35 0.1"/>
        <geom name="rear_right_contact" class="wheel" size="0.35"/>
      </body>

      <!--
        Steering knuckle (fork) at the front wheel centre, x = l3; its x axis is the wheel heading
        theta + beta. 10 kg, inertia of a 0.15 x 0.3 x 0.45 m box about its centre. [l3 r]
      -->
      <body name="front_knuckle" pos="3 0 0">
        <inertial pos="0 0 0" mass="10" diaginertia="0.24375 0.1875 0.09375"/>
        <!-- Mechanical steering range +-pi/3 (README, "Steering limit"). -->
        <joint name="steer" class="steer" range="-1.0471975511965976 1.0471975511965976"/>
        <geom name="fork_left" class="visual" type="box" pos="0 0.14 0.2" size="0.03 0.02 0.2" material="metal"/>
        <geom name="fork_right" class="visual" type="box" pos="0 -0.14 0.2" size="0.03 0.02 0.2"
          material="metal"/>
        <geom name="fork_crown" class="visual" type="box" pos="0 0 0.4" size="0.06 0.16 0.03" material="metal"/>
        <!-- Control point alpha: e ahead of the wheel centre, at wheel-centre height. [e] -->
        <site name="alpha" pos="0.5 0 0" size="0.1" group="2" material="marker"/>
        <body name="front_wheel">
          <inertial pos="0 0 0" mass="24" diaginertia="0.815 1.47 0.815"/>
          <joint name="front_roll" class="drive"/>
          <geom name="front_tyre" class="tyre" size="0.35 0.1"/>
          <geom name="front_contact" class="wheel" size="0.35"/>
        </body>
      </body>
    </body>
  </worldbody>

  <!--
    Front-wheel drive (the default): the rear motors have kv = 0, so the rear wheels roll freely on
    their bearings. robot_spec(drive="rear") gives them the class gain and zeroes the front motor's.
  -->
  <actuator>
    <velocity name="front_drive" class="drive" joint="front_roll"/>
    <velocity name="rear_left_drive" class="drive" joint="rear_left_roll" kv="0"/>
    <velocity name="rear_right_drive" class="drive" joint="rear_right_roll" kv="0"/>
    <position name="steer" class="steer" joint="steer" ctrlrange="-1.0471975511965976 1.0471975511965976"/>
  </actuator>
</mujoco>
