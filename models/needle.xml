<!-- needle-mj: skeleton of the torsionally compliant needle.
     The builder (needle_mj/model.py) appends N capsule links, their twist tendons and the
     roll drive to this file; nothing here depends on N. Numbers: models/README.md. -->
<mujoco model="needle">
  <compiler angle="radian" autolimits="true"/>

  <!-- discrete: the only integrator that treats tendon stiffness implicitly in position,
       which the stiff twist elements (GJ/Δs) need at the 25/3 ms step. Gravity plays no part
       in the roll dynamics; contacts are enabled only in scenes with obstacles.
       The timestep and the friction solref/solimp are NOT set here: the builder
       (needle_mj/model.py) sets them from NumericsParams, whose defaults live in constants.py;
       every other solver option is set here, once.
       refsafe off: the friction solref (1 ms) is below 2·timestep on purpose.
       jacobian dense and island off are speed settings only (the same Newton solve; the
       trajectory equals the sparse, island-splitting one within the Newton tolerance,
       tests/needle_mj/test_convergence.py): with nv = N = 16 roll DOFs and one chain that
       every constraint couples, the sparse bookkeeping and the island search cost more than
       they save (mj_step −15 to −20 %, models/README.md). -->
  <option integrator="discrete" gravity="0 0 0" solver="Newton" jacobian="dense">
    <flag contact="disable" refsafe="disable" island="disable"/>
  </option>

  <default>
    <default class="needle">
      <!-- absolute roll against the parallel-transport frame carried by the link's mocap parent;
           the builder sets each joint's armature (per metre of shaft × link length) -->
      <joint type="hinge" axis="0 0 1" limited="false"/>
      <geom type="capsule" contype="0" conaffinity="0" group="1" material="nitinol"/>
    </default>
    <default class="channel">
      <geom type="capsule" contype="0" conaffinity="0" group="2" material="channel"/>
    </default>
    <default class="tissue">
      <geom type="box" contype="0" conaffinity="0" group="2" material="tissue"/>
    </default>
    <default class="obstacle">
      <geom type="capsule" contype="0" conaffinity="0" group="3" material="obstacle"/>
    </default>
  </default>

  <asset>
    <material name="nitinol" rgba="0.75 0.76 0.78 1" specular="0.8" shininess="0.6"/>
    <material name="tip" rgba="0.95 0.55 0.1 1"/>
    <material name="channel" rgba="0.2 0.45 0.85 0.25"/>
    <material name="tissue" rgba="0.95 0.8 0.7 0.15"/>
    <material name="obstacle" rgba="0.8 0.15 0.2 0.6"/>
  </asset>
</mujoco>
