<mujoco model="tricycle scene">
  <!--
    One tricycle (tricycle.xml) at rest in the arena (arena.xml: floor, sky, lights, cameras,
    <option>), in MuJoCo Menagerie's form. Open it with
      python -m mujoco.viewer --mjcf models/scene_tricycle.xml
    The keyframe home is also the model's default state (qpos0, zero ctrl), so the viewer opens
    at it. See models/README.md, "Scenes".
  -->
  <include file="tricycle.xml"/>
  <include file="arena.xml"/>

  <!--
    Frames the car for the viewer's free camera (looking at center from 1.5 extent = 7.5 m) instead
    of the arena's 120 m field: center is the middle of the chassis envelope (l3/2, 0) at
    wheel-centre height r, extent a little more than its 4 m length. [l3 r]
  -->
  <statistic center="1.5 0 0.35" extent="5"/>

  <keyframe>
    <!--
      qpos: root (x y z, qw qx qy qz) with z = r, the chassis' rest height; then rear_left_roll,
      rear_right_roll, steer, front_roll. ctrl: front_drive, rear_left_drive, rear_right_drive,
      steer: wheels held still, steering at 0. [r]
    -->
    <key name="home" qpos="0 0 0.35 1 0 0 0 0 0 0 0" ctrl="0 0 0 0"/>
  </keyframe>
</mujoco>
