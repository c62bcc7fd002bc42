<mujoco model="carform arena">
  <!--
    The arena only: floor, sky, lights, cameras and the physics options. No robot is included here;
    carform_mj.world.build_world attaches one robot spec per car (prefixes car0/, car1/, ...), and
    scene_tricycle.xml / scene_ackermann.xml include it with one robot for the viewer.
    See models/README.md for why each number is what it is.
  -->
  <compiler angle="radian" autolimits="true"/>

  <!--
    2 ms: the stiffest explicit dynamics is the steering servo (natural frequency 20 rad/s, so
    omega*h = 0.04) and the wheel contacts (solref time constant 10 ms >= 2*h, MuJoCo's
    stability rule); the wheel velocity servos are integrated implicitly by implicitfast.
    Elliptic cones with impratio 10 (MuJoCo's tuning guide, for slip-sensitive contacts) stiffen
    the tyres' friction relative to their normal force: on the 9.7 m circle of beta = 0.3 at
    6 m/s the path radius is off by 0.002 %, against 0.05 % with the default pyramidal cones.
  -->
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>

  <!-- Centre and extent of the paper's +-60 m scenarios, for the free camera and the shadow map. -->
  <statistic center="0 0 0" extent="60"/>

  <visual>
    <global offwidth="1920" offheight="1080" azimuth="90" elevation="-50"/>
    <headlight diffuse="0.6 0.6 0.6" ambient="0.3 0.3 0.3" specular="0 0 0"/>
    <map znear="0.01" zfar="50"/>
    <quality shadowsize="4096"/>
  </visual>

  <asset>
    <texture name="skybox" type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="512"
      height="3072"/>
    <!--
      One texture image is 2 x 2 checker squares with a grid line on its edge; repeated 0.1 times per
      metre it gives 5 m squares and 10 m grid lines, readable in a top-down view of a 120 m field.
    -->
    <texture name="grid" type="2d" builtin="checker" mark="edge" rgb1="0.55 0.58 0.6" rgb2="0.48 0.51 0.54"
      markrgb="0.85 0.85 0.85" width="512" height="512"/>
    <material name="grid" texture="grid" texrepeat="0.1 0.1" texuniform="true" reflectance="0"/>
  </asset>

  <worldbody>
    <light name="sun" pos="0 0 80" dir="0.2 0.3 -1" directional="true" diffuse="0.6 0.6 0.6"
      specular="0.1 0.1 0.1" castshadow="true"/>
    <!-- 160 m x 160 m: the +-60 m scenarios with a 20 m border. Default contype/conaffinity 1. -->
    <geom name="floor" type="plane" size="80 80 0.05" material="grid" friction="1 0.005 0.0001"/>
    <!--
      top: orthographic (fovy is then the visible height in metres), x to the right and y up in the
      image, as in the paper's trajectory figures; at 16:9 it shows 124 m x 70 m.
      oblique: perspective view from the south-west, above the field.
    -->
    <camera name="top" pos="0 0 100" xyaxes="1 0 0 0 1 0" projection="orthographic" fovy="70"/>
    <camera name="oblique" pos="-40 -80 55" xyaxes="0.894 -0.447 0 0.234 0.468 0.852" fovy="45"/>
  </worldbody>
</mujoco>
