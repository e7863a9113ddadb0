<!-- The bare GesVLA tabletop: floor, table, lights and the two fixed scene cameras.

  World frame: z up, floor at z = 0, table top surface at z = 0.75 m. The arm (ARX5, later) stands
  at the -x end of the table on the `arm_mount` site and faces +x; the person who points stands at
  the +x end. sim/tabletop.py loads this file into an MjSpec, adds the objects (each on a free
  joint) and randomises the names below: texture/material `table`, lights `key` and `fill`,
  camera poses and intrinsics. Everything it needs to know about the table (top height, where
  objects may go, where the arm goes) it reads from the sites here, so this file is the one place
  that says how big the table is.
-->
<mujoco model="gesvla_tabletop">
  <compiler angle="radian" autolimits="true"/>

  <!-- Fixed extent: the near/far clip planes (znear, zfar times the extent) then do not change
       with the objects added, so depth precision is the same in every scene. -->
  <statistic center="0 0 0.75" extent="1"/>

  <visual>
    <global offwidth="1280" offheight="720" azimuth="150" elevation="-35"/>
    <map znear="0.01" zfar="30"/>
    <quality shadowsize="2048" offsamples="4"/>
    <headlight ambient="0.25 0.25 0.25" diffuse="0.2 0.2 0.2" specular="0 0 0"/>
  </visual>

  <asset>
    <texture name="skybox" type="skybox" builtin="gradient" rgb1="0.85 0.87 0.9" rgb2="0.45 0.47 0.5"
             width="256" height="256"/>
    <texture name="floor" type="2d" builtin="checker" rgb1="0.42 0.42 0.43" rgb2="0.38 0.38 0.39"
             mark="edge" markrgb="0.33 0.33 0.34" width="256" height="256"/>
    <material name="floor" texture="floor" texrepeat="6 6" texuniform="true"/>
    <!-- Randomised per scene (builtin, colours, grain, repeat). -->
    <texture name="table" type="2d" builtin="flat" rgb1="0.62 0.46 0.3" rgb2="0.55 0.4 0.26"
             mark="random" random="0.05" markrgb="0.5 0.36 0.22" width="256" height="256"/>
    <material name="table" texture="table" texrepeat="2 2" texuniform="true" specular="0.2"
              shininess="0.3"/>
    <material name="table_leg" rgba="0.25 0.25 0.27 1" specular="0.5" shininess="0.6"/>
  </asset>

  <worldbody>
    <light name="key" directional="true" pos="0 0 3" dir="0.3 0.4 -1" diffuse="0.7 0.7 0.7"
           specular="0.2 0.2 0.2" castshadow="true"/>
    <light name="fill" directional="true" pos="0 0 3" dir="-0.4 -0.2 -1" diffuse="0.25 0.25 0.25"
           specular="0 0 0" castshadow="false"/>

    <geom name="floor" type="plane" size="0 0 0.05" material="floor"/>

    <body name="table">
      <!-- 1.2 m x 0.9 m top, 4 cm thick, surface at z = 0.75. -->
      <geom name="table_top" type="box" pos="0 0 0.73" size="0.6 0.45 0.02" material="table"/>
      <geom name="table_leg_0" type="cylinder" pos="0.54 0.39 0.355" size="0.025 0.355" material="table_leg"/>
      <geom name="table_leg_1" type="cylinder" pos="0.54 -0.39 0.355" size="0.025 0.355" material="table_leg"/>
      <geom name="table_leg_2" type="cylinder" pos="-0.54 0.39 0.355" size="0.025 0.355" material="table_leg"/>
      <geom name="table_leg_3" type="cylinder" pos="-0.54 -0.39 0.355" size="0.025 0.355" material="table_leg"/>

      <!-- Where objects may stand: a box site on the surface; its half-sizes bound the object
           footprints. It leaves 0.2 m clear in front of the arm mount. -->
      <site name="workspace" type="box" pos="0.05 0 0.75" size="0.3 0.32 0.0005" rgba="0 0 0 0" group="5"/>

      <!-- Attachment frame for the arm: on the surface, 10 cm in from the -x edge, x toward the
           table centre, z up. Attach with spec.attach(arm_spec, site=spec.site("arm_mount")). -->
      <site name="arm_mount" type="cylinder" pos="-0.5 0 0.75" size="0.06 0.0005" rgba="0 0 0 0" group="5"/>
    </body>

    <!-- Scene cameras; sim/tabletop.py re-poses the rendered one per scene around these poses
         and writes its intrinsics. Sensor size equals the resolution, so focal lengths and the
         principal offset are in pixels. -->
    <camera name="global" pos="1.05 0 1.55" xyaxes="0 1 0 -0.6247 0 0.7809"
            resolution="1280 720" sensorsize="1280 720" focalpixel="925 925"/>
    <!-- The right-side view: the person points in this one (GesVLA uses only it for intent). -->
    <camera name="right" pos="0.05 -0.72 1.28" xyaxes="1 0 0 0 0.5928 0.8053"
            resolution="1280 720" sensorsize="1280 720" focalpixel="925 925"/>
  </worldbody>
</mujoco>
