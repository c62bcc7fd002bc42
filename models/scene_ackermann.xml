<mujoco model="ackermann scene">
  <!--
    One Ackermann car (ackermann.xml) at rest in the arena (arena.xml: floor, sky, lights, cameras,
    <option>), in MuJoCo Menagerie's form. Open it with
      python -m mujoco.viewer --mjcf models/scene_ackermann.xml
    The keyframe home is also the model's default state (qpos0, zero ctrl), so the viewer opens
    at it. See models/README.md, "Scenes".
  -->
  <include file="ackermann.xml"/>
  <include file="arena.xml"/>

  <!-- The car framed for the viewer's free camera, as in scene_tricycle.xml. [l3 r] -->
  <statistic center="1.5 0 0.35" extent="5"/>

  <keyframe>
    <!--
      qpos: root (x y z, qw qx qy qz) with z = r, the chassis' rest height; then rear_left_roll,
      rear_right_roll, steer_left, front_left_roll, steer_right, front_right_roll. ctrl:
      front_left_drive, front_right_drive, rear_left_drive, rear_right_drive, steer_left,
      steer_right: wheels held still, both knuckles at 0. [r]
    -->
    <key name="home" qpos="0 0 0.35 1 0 0 0 0 0 0 0 0 0" ctrl="0 0 0 0 0 0"/>
  </keyframe>
</mujoco>
