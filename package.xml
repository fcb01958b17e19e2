<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<!--
  The ROS 2 package view of this repository (colcon build type ament_python): one package,
  laser_ros, whose setup.py / setup.cfg / pyproject.toml install the three Python packages
  laser_ros, laser_train and sim_bridge, the console scripts into lib/laser_ros/ (for
  `ros2 run laser_ros <executable>`), and the launch file into share/laser_ros/launch/ (for
  `ros2 launch laser_ros laser_rollout.launch.py`). Keep <version> equal to pyproject.toml's.
-->
<package format="3">
  <name>laser_ros</name>
  <version>0.1.0</version>
  <description>
    LASER (Latent Space Adjoint Matching) offline RL on ROS 2: the policy node
    (laser_policy_node), the MuJoCo/OGBench simulation bridge (sim_bridge_node), the MCAP
    recorder (mcap_recorder), the trainer (laser-train) and rollout analysis.
  </description>
  <maintainer email="maintainers@users.noreply.laseron.example">LASER on ROS 2 maintainers</maintainer>
  <!-- The repository has no LICENSE file and pyproject.toml declares none: Apache-2.0 is a
       placeholder (the usual ROS 2 default) until the owners pick one. -->
  <license>Apache-2.0</license>

  <!-- ROS 2 packages the nodes use at run time (laser_ros.msgs.definitions, laser_ros.comm). -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>trajectory_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <!-- laser_rollout.launch.py (launch's ExecuteProcess; `ros2 launch`) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>ros2launch</exec_depend>

  <!-- Python dependencies with an apt-backed rosdep key. The rest come from pip, pinned in
       pyproject.toml [project.dependencies], into the Python environment that ROS uses:
       torch==2.13.0 (CPU wheel; rosdep's python3-torch is Ubuntu's much older build, so it is
       deliberately not listed), mujoco, ogbench==1.2.2, gymnasium, safetensors, tensorboard,
       cyclonedds==11.0.1, rosbags==0.11.9, mcap, ninja, imageio-ffmpeg. -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-pil</exec_depend>

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
