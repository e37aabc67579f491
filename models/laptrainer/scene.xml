<!--
  The laparoscopic trainer (laptrainer.xml) in a box trainer: a table (floor), a box with four walls and
  a translucent abdominal top plate holding the two instrument trocars, a task platform inside, a fixed
  laparoscope camera "endoscope" through an optical port between the instrument trocars (with its own
  light), a wide "overview" camera, and the task frame site "task"
  (origin at the workspace centre on the platform surface, z up).
  Open it in MuJoCo's viewer (command in README.md).
-->
<mujoco model="laptrainer scene">
  <include file="laptrainer.xml"/>

  <!-- implicitfast: actuator damping is integrated implicitly (stable at 2 ms with stiff position loops);
       MuJoCo 4 refuses flex elasticity under implicit/implicitfast, so elastic tissue needs discrete. -->
  <option timestep="0.002" integrator="implicitfast"/>

  <statistic center="0 0.03 0.12" extent="0.5"/>

  <visual>
    <!-- A dim headlight: most of the light in the box comes from the laparoscope's own light. -->
    <headlight diffuse="0.25 0.25 0.25" ambient="0.2 0.2 0.2" specular="0 0 0"/>
    <rgba haze="0.15 0.25 0.35 1"/>
    <global azimuth="150" elevation="-25" offwidth="640" offheight="480"/>
  </visual>

  <asset>
    <texture type="skybox" builtin="gradient" rgb1="0.3 0.5 0.7" rgb2="0 0 0" width="256" height="1536"/>
    <!-- The table under the box and the box's base: a plain dark matte board (no checkerboard). -->
    <texture type="2d" name="table" builtin="flat" rgb1="0.16 0.15 0.14" mark="random" random="0.08"
      markrgb="0.22 0.2 0.18" width="256" height="256"/>
    <material name="table" texture="table" texuniform="true" texrepeat="8 8" specular="0.05" shininess="0.1"/>
    <!-- The task platform: a pinkish foam pad, as under the organs of a box-trainer model. -->
    <texture type="2d" name="pad" builtin="flat" rgb1="0.62 0.42 0.38" mark="random" random="0.15"
      markrgb="0.52 0.33 0.3" width="256" height="256"/>
    <material name="pad" texture="pad" texuniform="true" texrepeat="6 6" specular="0.1" shininess="0.2"/>
  </asset>

  <default>
    <default class="trainer">
      <!-- The box shell is visual only: the instruments cannot reach it inside their joint ranges. -->
      <default class="shell">
        <geom type="box" contype="0" conaffinity="0" group="2" rgba="0.22 0.24 0.27 1"/>
      </default>
      <!-- Supports collide with the tool tips and with the props and tissue added by lapsim.sim. -->
      <default class="support">
        <geom type="box" contype="1" conaffinity="1" condim="3" group="2" rgba="0.45 0.52 0.42 1"/>
      </default>
    </default>
  </default>

  <worldbody>
    <light name="room" pos="0 -0.3 1.2" dir="0 0.25 -1" directional="true"/>
    <geom name="floor" size="0 0 0.05" type="plane" material="table" contype="1" conaffinity="1"/>

    <!-- Box trainer: outside 0.46 x 0.40 x 0.243 m, inside x in [-0.22, 0.22], y in [-0.16, 0.22]. -->
    <body name="trainer" childclass="trainer">
      <geom name="wall_left" class="shell" pos="-0.225 0.03 0.1185" size="0.005 0.2 0.1185"/>
      <geom name="wall_right" class="shell" pos="0.225 0.03 0.1185" size="0.005 0.2 0.1185"/>
      <geom name="wall_back" class="shell" pos="0 0.225 0.1185" size="0.22 0.005 0.1185"/>
      <geom name="wall_front" class="shell" pos="0 -0.165 0.1185" size="0.22 0.005 0.1185"
        rgba="0.22 0.24 0.27 0.3"/>
      <!-- Abdominal top plate, 6 mm thick, mid-plane z = 0.24 m (the fulcrum height of both trocars). -->
      <geom name="top_plate" class="shell" pos="0 0.03 0.24" size="0.23 0.2 0.003"
        rgba="0.85 0.55 0.5 0.3"/>
      <!-- Task platform: 0.25 x 0.20 m, surface at z = 0.06 m. -->
      <geom name="platform" class="support" pos="0 0.06 0.03" size="0.125 0.1 0.03" material="pad"
        rgba="1 1 1 1"/>
      <site name="task" pos="0 0.06 0.06" size="0.004" group="4" rgba="0 0.8 0.2 1"/>

      <!-- 10 mm 0-degree laparoscope through the optical port (-0.02, 0.0159, 0.24) in the top plate,
           between the instrument trocars: lens 60 mm inside the box, 95 mm from (-0.02, 0.075, 0.095), the
           middle of the task scenes' anatomy, looking down 69 degrees from horizontal (view direction
           (0, 0.361, -0.933)), so that the instrument shafts run from the tips toward the image bottom
           corners instead of across the organs. fovy 70 degrees, as the 70-75 degree field of standard
           laparoscopes. Its light sits on the lens, shines along the view axis, and belongs to the same
           body as the camera, so it moves with it. -->
      <geom name="laparoscope" class="shell" type="cylinder" size="0.005"
        fromto="-0.02 -0.00983 0.31415  -0.02 0.03890 0.18826" rgba="0.5 0.5 0.52 1"/>
      <camera name="endoscope" pos="-0.02 0.04071 0.18359" xyaxes="1 0 0 0 0.93257 0.36099" fovy="70"/>
      <light name="endoscope_light" mode="fixed" pos="-0.02 0.04071 0.18359" dir="0 0.36099 -0.93257"
        cutoff="55" exponent="4" diffuse="0.75 0.72 0.68" specular="0.15 0.15 0.15" attenuation="1 0 0"
        castshadow="false"/>
      <!-- A wide view of the whole box interior from the operator's front right (not an endoscope). -->
      <camera name="overview" pos="0.09 -0.14 0.225" xyaxes="0.9119 0.4104 0 -0.1906 0.4235 0.8856" fovy="60"/>
    </body>
  </worldbody>
</mujoco>
