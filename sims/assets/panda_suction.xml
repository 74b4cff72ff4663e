<!--
  Franka Emika Panda with a suction tool, capsule collision geometry.

  Kinematics: the modified-DH table and joint limits published in Franka's documentation
  (a = 0, 0, 0, 0.0825, -0.0825, 0, 0.088; d = 0.333, 0, 0.316, 0, 0.384, 0, 0;
  alpha = 0, -pi/2, pi/2, pi/2, -pi/2, pi/2, pi/2; flange d = 0.107). Every body frame is the
  DH frame of its link and every joint sits at its body origin, rotating about the body's z.
  Collision geometry: hand-sized capsules around each link (an approximation of the real
  housings, slightly generous). Tool: a 0.30 m assembly from the flange to the tcp site
  (adapter, shaft and cup), pointing along link7's +z.
  The base sits at the model origin; the scene places it.
-->
<mujoco model="panda_suction">
  <compiler angle="radian" autolimits="true"/>
  <default>
    <default class="robot">
      <joint type="hinge" axis="0 0 1" damping="0"/>
      <geom type="capsule" contype="1" conaffinity="1" group="1" rgba="0.92 0.92 0.95 1" density="1000"/>
    </default>
  </default>
  <worldbody>
    <body name="link0" childclass="robot">
      <geom name="link0_c0" fromto="-0.04 0 0.05 0.02 0 0.05" size="0.09"/>
      <geom name="link0_c1" fromto="0 0 0.05 0 0 0.14" size="0.075"/>
      <body name="link1" pos="0 0 0.333">
        <joint name="joint1" range="-2.8973 2.8973"/>
        <geom name="link1_c0" fromto="0 0 -0.19 0 0 -0.02" size="0.065"/>
        <body name="link2" quat="0.70710678 -0.70710678 0 0">
          <joint name="joint2" range="-1.7628 1.7628"/>
          <geom name="link2_c0" fromto="0 0 -0.065 0 0 0.065" size="0.063"/>
          <geom name="link2_c1" fromto="0 0 0 0 -0.19 0" size="0.06"/>
          <body name="link3" pos="0 -0.316 0" quat="0.70710678 0.70710678 0 0">
            <joint name="joint3" range="-2.8973 2.8973"/>
            <geom name="link3_c0" fromto="0 0 -0.13 0 0 -0.01" size="0.06"/>
            <geom name="link3_c1" fromto="0 0 0 0.0825 0 0" size="0.055"/>
            <body name="link4" pos="0.0825 0 0" quat="0.70710678 0.70710678 0 0">
              <joint name="joint4" range="-3.0718 -0.0698"/>
              <geom name="link4_c0" fromto="0 0 -0.055 0 0 0.055" size="0.058"/>
              <geom name="link4_c1" fromto="0 0 0 -0.0825 0.09 0" size="0.055"/>
              <body name="link5" pos="-0.0825 0.384 0" quat="0.70710678 -0.70710678 0 0">
                <joint name="joint5" range="-2.8973 2.8973"/>
                <geom name="link5_c0" fromto="0 0 -0.29 0 0 -0.06" size="0.055"/>
                <geom name="link5_c1" fromto="0 0.07 -0.1 0 0.07 -0.02" size="0.035"/>
                <body name="link6" quat="0.70710678 0.70710678 0 0">
                  <joint name="joint6" range="-0.0175 3.7525"/>
                  <geom name="link6_c0" fromto="0 0 -0.04 0 0 0.04" size="0.05"/>
                  <geom name="link6_c1" fromto="0 0 0 0.088 0 0" size="0.048"/>
                  <body name="link7" pos="0.088 0 0" quat="0.70710678 0.70710678 0 0">
                    <joint name="joint7" range="-2.8973 2.8973"/>
                    <geom name="link7_c0" fromto="0 0 -0.03 0 0 0.08" size="0.045"/>
                    <body name="tool" pos="0 0 0.107">
                      <geom name="tool_adapter" type="cylinder" fromto="0 0 -0.02 0 0 0.03" size="0.03"/>
                      <geom name="tool_shaft" fromto="0 0 0.03 0 0 0.285" size="0.012" rgba="0.3 0.3 0.35 1"/>
                      <geom name="tool_cup" type="cylinder" fromto="0 0 0.286 0 0 0.30" size="0.0125" rgba="0.1 0.1 0.1 1"/>
                      <site name="tcp" pos="0 0 0.30" size="0.004" rgba="1 0 0 1"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <!--
    Allowed self-contacts: exactly the pairs that overlap by construction. Each pair of
    adjacent bodies shares a joint housing and its capsules overlap at every configuration
    (100% of 2,000 uniform random configurations within the limits); no other pair overlaps
    at more than about a quarter of them (link5/link7 at ~26%, only near the ends of joint6's
    range: a real hand-forearm collision, kept). MuJoCo already drops parent-child pairs
    itself (filterparent) except link0/link1, link0 being welded to the world; all are listed
    so that this document alone states the allowed pairs.
  -->
  <contact>
    <exclude body1="link0" body2="link1"/>
    <exclude body1="link1" body2="link2"/>
    <exclude body1="link2" body2="link3"/>
    <exclude body1="link3" body2="link4"/>
    <exclude body1="link4" body2="link5"/>
    <exclude body1="link5" body2="link6"/>
    <exclude body1="link6" body2="link7"/>
    <exclude body1="link7" body2="tool"/>
  </contact>
</mujoco>
