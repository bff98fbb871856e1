<!-- needle-mj scene: the needle, the tissue block at the entry point (insertion frame:
     origin at the entry, +z the initial insertion direction) and a light. The builder adds
     the bronchoscope channel centreline and, for the lung, airway/vessel obstacles. -->
<mujoco model="needle_scene">
  <include file="needle.xml"/>

  <visual>
    <global offwidth="1280" offheight="720"/>
    <map znear="0.001"/>
  </visual>

  <worldbody>
    <light name="key" pos="0.3 -0.3 0.4" dir="-0.5 0.5 -0.6" directional="true"/>
    <!-- 120 × 120 × 100 mm block; targets lie at 40–75 mm depth -->
    <geom name="tissue_block" class="tissue" pos="0 0 0.05" size="0.06 0.06 0.05"/>
  </worldbody>
</mujoco>
