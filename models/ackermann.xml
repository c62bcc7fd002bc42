<mujoco model="ackermann">
  <!--
    Four-wheel car with Ackermann steering: two steered front wheels on separate knuckles, a rigid
    rear axle with one motor per wheel (an electronic differential). Same dimensions as
    tricycle.xml: track 2 l1 = 3.0 m, wheelbase l3 = 3.0 m, wheel radius r = 0.35 m. The paper's
    steering angle beta is that of a virtual wheel at the front-axle centre; the two knuckle angles
    follow cot(beta_left) = cot(beta) - l1/l3, cot(beta_right) = cot(beta) + l1/l3
    (carform_mj.carmodel.ackermann_angles; docs/conventions.md explains why not the paper's
    2 l1/l3).
    carform_mj.world.robot_spec() edits the numbers marked [l1], [l3], [r] for other VehicleParams.

    Frame: the chassis frame origin is the rear-axle midpoint, x forward, y left, z up, at
    wheel-centre height. The site front_axle marks the front-axle centre; alpha, which depends on
    beta, is computed from it in code (alpha = front_axle + e (cos(theta+beta), sin(theta+beta))).
  -->
  <compiler angle="radian" autolimits="true"/>

  <default>
    <default class="ackermann">
      <default class="visual">
        <geom group="2" contype="0" conaffinity="0"/>
        <default class="tyre">
          <geom type="cylinder" zaxis="0 1 0" material="tyre"/>
        </default>
      </default>
      <default class="collision">
        <geom group="3"/>
        <!--
          Collision bits as in tricycle.xml: 1 = world, 2 = chassis; wheels touch the world only.
          The wheel class is tricycle.xml's, and so is the slip tyre that sets its condim to 1.
        -->
        <default class="chassis">
          <geom type="box" contype="2" conaffinity="3" condim="3" friction="0.5 0.005 0.0001"/>
        </default>
        <default class="wheel">
          <geom type="sphere" contype="0" conaffinity="1" condim="3" priority="1" friction="1 0.005 0.0001"
            solref="0.01 1"/>
        </default>
      </default>
      <default class="drive">
        <joint type="hinge" axis="0 1 0" armature="0.1" damping="0.1"/>
        <velocity kv="500" ctrlrange="-40 40" forcerange="-400 400"/>
      </default>
      <!--
        Knuckle hinges. Their stops are the mechanical range of the virtual wheel, +-0.55 rad, in the
        Ackermann relation: the inner wheel 41.5 deg, the outer 25.1 deg (README, "Steering limit").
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
    <material name="paint" rgba="0.15 0.45 0.8 1"/>
    <material name="glass" rgba="0.2 0.25 0.3 1"/>
    <material name="metal" rgba="0.35 0.36 0.4 1"/>
    <material name="tyre" rgba="0.1 0.1 0.1 1"/>
    <material name="marker" rgba="0.9 0.1 0.1 1"/>
  </asset>

  <worldbody>
    <!-- [r] z = r: wheels touch the floor. -->
    <body name="chassis" pos="0 0 0.35" childclass="ackermann">
      <!-- Strip for dm_control entities, as in tricycle.xml. -->
      <freejoint name="root"/>
      <!-- 360 kg as a uniform box filling the collision envelope. [l1 l3 r] -->
      <inertial pos="1.5 0 0.25" mass="360" diaginertia="351 504.3 806.7"/>
      <geom name="chassis_collision" class="chassis" pos="1.5 0 0.25" size="2 1.65 0.45"/>
      <geom name="rear_axle" class="visual" type="box" size="0.05 1.5 0.05" material="metal"/>
      <geom name="front_axle" class="visual" type="box" pos="3 0 0" size="0.05 1.5 0.05" material="metal"/>
      <geom name="body" class="visual" type="box" pos="1.5 0 0.5" size="1.9 1.3 0.1" material="paint"/>
      <!-- Cabin towards the rear: shows the heading in a top-down view. -->
      <geom name="cabin" class="visual" type="box" pos="1.1 0 0.6" size="0.9 1.1 0.075" material="glass"/>
      <site name="front_axle" pos="3 0 0" size="0.1" group="2" material="marker"/>

      <!-- Wheels: 24 kg solid cylinders, radius r, width 0.2 m. [l1 l3 r] -->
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
      <!-- Knuckles at the front wheel centres (zero scrub radius): 10 kg each, as in tricycle.xml. -->
      <body name="front_left_knuckle" pos="3 1.5 0">
        <inertial pos="0 0 0" mass="10" diaginertia="0.24375 0.1875 0.09375"/>
        <joint name="steer_left" class="steer" range="-0.438749797834893 0.723983762921343"/>
        <body name="front_left_wheel">
          <inertial pos="0 0 0" mass="24" diaginertia="0.815 1.47 0.815"/>
          <joint name="front_left_roll" class="drive"/>
          <geom name="front_left_tyre" class="tyre" size="0.35 0.1"/>
          <geom name="front_left_contact" class="wheel" size="0.35"/>
        </body>
      </body>
      <body name="front_right_knuckle" pos="3 -1.5 0">
        <inertial pos="0 0 0" mass="10" diaginertia="0.24375 0.1875 0.09375"/>
        <joint name="steer_right" class="steer" range="-0.723983762921343 0.438749797834893"/>
        <body name="front_right_wheel">
          <inertial pos="0 0 0" mass="24" diaginertia="0.815 1.47 0.815"/>
          <joint name="front_right_roll" class="drive"/>
          <geom name="front_right_tyre" class="tyre" size="0.35 0.1"/>
          <geom name="front_right_contact" class="wheel" size="0.35"/>
        </body>
      </body>
    </body>
  </worldbody>

  <!--
    Rear-wheel drive (the default for this model): the front motors have kv = 0, so the front
    wheels roll freely. robot_spec(drive="front") swaps the gains.
  -->
  <actuator>
    <velocity name="front_left_drive" class="drive" joint="front_left_roll" kv="0"/>
    <velocity name="front_right_drive" class="drive" joint="front_right_roll" kv="0"/>
    <velocity name="rear_left_drive" class="drive" joint="rear_left_roll"/>
    <velocity name="rear_right_drive" class="drive" joint="rear_right_roll"/>
    <position name="steer_left" class="steer" joint="steer_left" ctrlrange="-0.438749797834893 0.723983762921343"/>
    <position name="steer_right" class="steer" joint="steer_right" ctrlrange="-0.723983762921343 0.438749797834893"/>
  </actuator>
</mujoco>
