<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>graph_slam_backend</name>
  <version>0.1.0</version>
  <description>
    Optimization back-end of a graph SLAM system: 2D/3D pose-graph optimization
    (Gauss-Newton / Levenberg-Marquardt), g2o file I/O, marginal covariances and
    a ROS 2 node that optimizes a pose graph built from odometry and loop closures.
  </description>
  <maintainer email="maintainer@example.com">graph_slam_backend maintainers</maintainer>
  <license>Apache-2.0</license>

  <!-- setup.py compiles the solver's loops (graph_slam_backend/solver/loops.pyx) with
       Cython and the C compiler; without them the build still succeeds and the numpy
       kernels run. -->
  <build_depend>cython3</build_depend>
  <build_depend>python3-dev</build_depend>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>nav_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>tf2_msgs</exec_depend>
  <!-- Optional at run time: used when importable (pip-only installs have no tf2_ros). -->
  <exec_depend>tf2_ros</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <!-- also what the compiled loops call for LAPACK (scipy.linalg.cython_lapack) -->
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- launch/backend.launch.py (ros2 launch); not needed by the executables themselves. -->
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>

  <!-- colcon test runs pytest (setup.py declares it too: extras_require["test"]). -->
  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
