<?xml version="1.0"?>
<!-- Sharpa Wave right hand, kinematics only (no meshes, no inertia).
     Written for this project from the published joint origins, axes and limits of the
     Sharpa Wave V3.0.4 description. Frames: right_hand_C_MC is the palm frame
     (x palmar, y towards the thumb, z along the fingers); right_<finger>_elastomer is the
     fingertip pad frame and right_<finger>_fingertip the fingertip point (z along the
     distal phalanx, x palmar). Every revolute joint turns about its frame's z axis.
     Joint order: thumb CMC_FE, CMC_AA, MCP_FE, MCP_AA, IP; index, middle, ring MCP_FE,
     MCP_AA, PIP, DIP; little CMC, MCP_FE, MCP_AA, PIP, DIP. -->
<robot name="sharpa_wave_right_kinematics">
  <link name="right_hand_C_MC"/>

  <!-- thumb -->
  <link name="right_thumb_CMC_VL"/>
  <joint name="right_thumb_CMC_FE" type="revolute">
    <parent link="right_hand_C_MC"/>
    <child link="right_thumb_CMC_VL"/>
    <origin xyz="0.01 0.026 0.0214" rpy="3.1416 0 1.5708"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.1745" upper="1.9199" effort="3.3" velocity="11.84076833"/>
  </joint>
  <link name="right_thumb_MC"/>
  <joint name="right_thumb_CMC_AA" type="revolute">
    <parent link="right_thumb_CMC_VL"/>
    <child link="right_thumb_MC"/>
    <origin xyz="0 -0.005 0" rpy="-1.5708 0.7854 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.3491" upper="0.3491" effort="3.3" velocity="11.84076833"/>
  </joint>
  <link name="right_thumb_MCP_VL"/>
  <joint name="right_thumb_MCP_FE" type="revolute">
    <parent link="right_thumb_MC"/>
    <child link="right_thumb_MCP_VL"/>
    <origin xyz="0.065 -0.006 0.010392" rpy="0.5236 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.5236" upper="1.3963" effort="1.864" velocity="16.07692878"/>
  </joint>
  <link name="right_thumb_PP"/>
  <joint name="right_thumb_MCP_AA" type="revolute">
    <parent link="right_thumb_MCP_VL"/>
    <child link="right_thumb_PP"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.3491" upper="0.3491" effort="1.864" velocity="16.07692878"/>
  </joint>
  <link name="right_thumb_DP"/>
  <joint name="right_thumb_IP" type="revolute">
    <parent link="right_thumb_PP"/>
    <child link="right_thumb_DP"/>
    <origin xyz="0.039 0 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="1.7453" effort="0.638" velocity="11.61831603"/>
  </joint>
  <link name="right_thumb_elastomer"/>
  <joint name="right_thumb_elastomer_fix_joint" type="fixed">
    <parent link="right_thumb_DP"/>
    <child link="right_thumb_elastomer"/>
    <origin xyz="0 0 0" rpy="1.5708 -1.5708 0"/>
  </joint>
  <link name="right_thumb_fingertip"/>
  <joint name="right_thumb_fingertip_fix_joint" type="fixed">
    <parent link="right_thumb_elastomer"/>
    <child link="right_thumb_fingertip"/>
    <origin xyz="0 -0.027611 0" rpy="1.5708 1.5708 0"/>
  </joint>

  <!-- index -->
  <link name="right_index_MCP_VL"/>
  <joint name="right_index_MCP_FE" type="revolute">
    <parent link="right_hand_C_MC"/>
    <child link="right_index_MCP_VL"/>
    <origin xyz="0.001 0.0303 0.0959" rpy="0 -1.5708 -1.5708"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.17453293" upper="1.5708" effort="1.864" velocity="16.07692878"/>
  </joint>
  <link name="right_index_PP"/>
  <joint name="right_index_MCP_AA" type="revolute">
    <parent link="right_index_MCP_VL"/>
    <child link="right_index_PP"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.3491" upper="0.3491" effort="1.864" velocity="16.07692878"/>
  </joint>
  <link name="right_index_MP"/>
  <joint name="right_index_PIP" type="revolute">
    <parent link="right_index_PP"/>
    <child link="right_index_MP"/>
    <origin xyz="0.047 0 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="1.7453" effort="0.638" velocity="11.61831603"/>
  </joint>
  <link name="right_index_DP"/>
  <joint name="right_index_DIP" type="revolute">
    <parent link="right_index_MP"/>
    <child link="right_index_DP"/>
    <origin xyz="0.0315 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="1.3963" effort="0.189369" velocity="14.66594768"/>
  </joint>
  <link name="right_index_elastomer"/>
  <joint name="right_index_elastomer_fix_joint" type="fixed">
    <parent link="right_index_DP"/>
    <child link="right_index_elastomer"/>
    <origin xyz="0 0 0" rpy="1.5708 -1.5708 0"/>
  </joint>
  <link name="right_index_fingertip"/>
  <joint name="right_index_fingertip_fix_joint" type="fixed">
    <parent link="right_index_elastomer"/>
    <child link="right_index_fingertip"/>
    <origin xyz="0 -0.026009 0" rpy="1.5708 1.5708 0"/>
  </joint>

  <!-- middle -->
  <link name="right_middle_MCP_VL"/>
  <joint name="right_middle_MCP_FE" type="revolute">
    <parent link="right_hand_C_MC"/>
    <child link="right_middle_MCP_VL"/>
    <origin xyz="0 0.01 0.0989" rpy="0 -1.5708 -1.5708"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.17453293" upper="1.5708" effort="1.864" velocity="16.07692878"/>
  </joint>
  <link name="right_middle_PP"/>
  <joint name="right_middle_MCP_AA" type="revolute">
    <parent link="right_middle_MCP_VL"/>
    <child link="right_middle_PP"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.3491" upper="0.3491" effort="1.864" velocity="16.07692878"/>
  </joint>
  <link name="right_middle_MP"/>
  <joint name="right_middle_PIP" type="revolute">
    <parent link="right_middle_PP"/>
    <child link="right_middle_MP"/>
    <origin xyz="0.047 0 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="1.7453" effort="0.638" velocity="11.61831603"/>
  </joint>
  <link name="right_middle_DP"/>
  <joint name="right_middle_DIP" type="revolute">
    <parent link="right_middle_MP"/>
    <child link="right_middle_DP"/>
    <origin xyz="0.0315 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="1.3963" effort="0.189369" velocity="14.66594768"/>
  </joint>
  <link name="right_middle_elastomer"/>
  <joint name="right_middle_elastomer_fix_joint" type="fixed">
    <parent link="right_middle_DP"/>
    <child link="right_middle_elastomer"/>
    <origin xyz="0 0 0" rpy="1.5707963267949 -1.5707963267949 0"/>
  </joint>
  <link name="right_middle_fingertip"/>
  <joint name="right_middle_fingertip_fix_joint" type="fixed">
    <parent link="right_middle_elastomer"/>
    <child link="right_middle_fingertip"/>
    <origin xyz="0 -0.0260092574262507 0" rpy="1.5707963267949 1.5707963267949 0"/>
  </joint>

  <!-- ring -->
  <link name="right_ring_MCP_VL"/>
  <joint name="right_ring_MCP_FE" type="revolute">
    <parent link="right_hand_C_MC"/>
    <child link="right_ring_MCP_VL"/>
    <origin xyz="0.0015 -0.0103 0.0929" rpy="0 -1.5708 -1.5708"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.17453293" upper="1.5708" effort="1.864" velocity="16.07692878"/>
  </joint>
  <link name="right_ring_PP"/>
  <joint name="right_ring_MCP_AA" type="revolute">
    <parent link="right_ring_MCP_VL"/>
    <child link="right_ring_PP"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.3491" upper="0.3491" effort="1.864" velocity="16.07692878"/>
  </joint>
  <link name="right_ring_MP"/>
  <joint name="right_ring_PIP" type="revolute">
    <parent link="right_ring_PP"/>
    <child link="right_ring_MP"/>
    <origin xyz="0.047 0 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="1.7453" effort="0.638" velocity="11.61831603"/>
  </joint>
  <link name="right_ring_DP"/>
  <joint name="right_ring_DIP" type="revolute">
    <parent link="right_ring_MP"/>
    <child link="right_ring_DP"/>
    <origin xyz="0.0315 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="1.3963" effort="0.189369" velocity="14.66594768"/>
  </joint>
  <link name="right_ring_elastomer"/>
  <joint name="right_ring_elastomer_fix_joint" type="fixed">
    <parent link="right_ring_DP"/>
    <child link="right_ring_elastomer"/>
    <origin xyz="0 0 0" rpy="1.5708 -1.5708 0"/>
  </joint>
  <link name="right_ring_fingertip"/>
  <joint name="right_ring_fingertip_fix_joint" type="fixed">
    <parent link="right_ring_elastomer"/>
    <child link="right_ring_fingertip"/>
    <origin xyz="0 -0.0260092574262503 0" rpy="1.5707963267949 1.5707963267949 0"/>
  </joint>

  <!-- little -->
  <link name="right_little_MC"/>
  <joint name="right_little_CMC" type="revolute">
    <parent link="right_hand_C_MC"/>
    <child link="right_little_MC"/>
    <origin xyz="0.01136 -0.0263 0.0869" rpy="0 0 3.1416"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="0.2618" effort="0.5285" velocity="35.07416159"/>
  </joint>
  <link name="right_little_MCP_VL"/>
  <joint name="right_little_MCP_FE" type="revolute">
    <parent link="right_little_MC"/>
    <child link="right_little_MCP_VL"/>
    <origin xyz="0.00836 0.0048 0" rpy="1.5708 -1.5708 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.17453293" upper="1.5708" effort="1.864" velocity="16.07692878"/>
  </joint>
  <link name="right_little_PP"/>
  <joint name="right_little_MCP_AA" type="revolute">
    <parent link="right_little_MCP_VL"/>
    <child link="right_little_PP"/>
    <origin xyz="0 0 0" rpy="-1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-0.3491" upper="0.3491" effort="1.864" velocity="16.07692878"/>
  </joint>
  <link name="right_little_MP"/>
  <joint name="right_little_PIP" type="revolute">
    <parent link="right_little_PP"/>
    <child link="right_little_MP"/>
    <origin xyz="0.047 0 0" rpy="1.5708 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="1.7453" effort="0.638" velocity="11.61831603"/>
  </joint>
  <link name="right_little_DP"/>
  <joint name="right_little_DIP" type="revolute">
    <parent link="right_little_MP"/>
    <child link="right_little_DP"/>
    <origin xyz="0.0315 0 0" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="0" upper="1.3963" effort="0.189369" velocity="14.66594768"/>
  </joint>
  <link name="right_little_elastomer"/>
  <joint name="right_little_elastomer_fix_joint" type="fixed">
    <parent link="right_little_DP"/>
    <child link="right_little_elastomer"/>
    <origin xyz="0 0 0" rpy="1.5708 -1.5708 0"/>
  </joint>
  <link name="right_little_fingertip"/>
  <joint name="right_little_fingertip_fix_joint" type="fixed">
    <parent link="right_little_elastomer"/>
    <child link="right_little_fingertip"/>
    <origin xyz="0 -0.026009 0" rpy="1.5708 1.5708 0"/>
  </joint>
</robot>
