<?xml version="1.0" encoding="UTF-8"?>
<!--
  ROS 2 security (SROS2) permissions policy of graph_slam_backend: exactly the topics the
  node publishes and subscribes to and the services it answers, its parameter services
  included, for the node name graph_slam_backend in the root namespace with the default
  topic names (remapped inputs, a namespace or another node name: edit ns, node and the
  names below). Two enclaves: /graph_slam_backend for the plain node, and
  /graph_slam_backend_managed for the managed one (the lifecycle node adds its lifecycle
  services and transition_event).

  A name starting with / is absolute, ~/ is under the node (/graph_slam_backend/...), any
  other is relative to the profile's ns. The README's "Security" section says how to build
  a keystore from this file and start the node in an enclave;
  test/test_security_policy.py checks the file against the running node's topics and
  services.
-->
<policy version="0.2.0">
  <enclaves>
    <enclave path="/graph_slam_backend">
      <profiles>
        <profile ns="/" node="graph_slam_backend">
          <topics publish="ALLOW">
            <topic>optimized_path</topic>  <!-- keyframe poses (latched) -->
            <topic>corrected_pose</topic>  <!-- the corrected odometry pose -->
            <topic>map_to_odom</topic>  <!-- the map -> odom transform (latched) -->
            <topic>graph_markers</topic>  <!-- RViz / Foxglove markers (latched) -->
            <topic>/diagnostics</topic>  <!-- diagnostic_msgs/DiagnosticArray (diagnostics_period) -->
            <topic>/tf</topic>  <!-- map -> odom on tf (a ROS install has tf2_ros; publish_tf) -->
            <topic>/rosout</topic>  <!-- the node's log -->
            <topic>/parameter_events</topic>  <!-- rclpy: parameter changes -->
          </topics>
          <topics subscribe="ALLOW">
            <topic>odometry</topic>  <!-- input: the front-end's odometry -->
            <topic>loop_closure</topic>  <!-- input: the front-end's loop closures -->
            <topic>/clock</topic>  <!-- use_sim_time: true -->
          </topics>
          <services reply="ALLOW">
            <service>~/optimize</service>
            <service>~/reset</service>
            <service>~/save_graph</service>
            <service>~/stats</service>
            <service>~/pause</service>
            <service>~/resume</service>
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
            <service>~/get_type_description</service>
          </services>
        </profile>
      </profiles>
    </enclave>
    <enclave path="/graph_slam_backend_managed">
      <profiles>
        <profile ns="/" node="graph_slam_backend">
          <topics publish="ALLOW">
            <topic>optimized_path</topic>  <!-- keyframe poses (latched) -->
            <topic>corrected_pose</topic>  <!-- the corrected odometry pose -->
            <topic>map_to_odom</topic>  <!-- the map -> odom transform (latched) -->
            <topic>graph_markers</topic>  <!-- RViz / Foxglove markers (latched) -->
            <topic>/diagnostics</topic>  <!-- diagnostic_msgs/DiagnosticArray (diagnostics_period) -->
            <topic>/tf</topic>  <!-- map -> odom on tf (a ROS install has tf2_ros; publish_tf) -->
            <topic>/rosout</topic>  <!-- the node's log -->
            <topic>/parameter_events</topic>  <!-- rclpy: parameter changes -->
            <topic>~/transition_event</topic>
          </topics>
          <topics subscribe="ALLOW">
            <topic>odometry</topic>  <!-- input: the front-end's odometry -->
            <topic>loop_closure</topic>  <!-- input: the front-end's loop closures -->
            <topic>/clock</topic>  <!-- use_sim_time: true -->
          </topics>
          <services reply="ALLOW">
            <service>~/optimize</service>
            <service>~/reset</service>
            <service>~/save_graph</service>
            <service>~/stats</service>
            <service>~/pause</service>
            <service>~/resume</service>
            <service>~/describe_parameters</service>
            <service>~/get_parameter_types</service>
            <service>~/get_parameters</service>
            <service>~/list_parameters</service>
            <service>~/set_parameters</service>
            <service>~/set_parameters_atomically</service>
            <service>~/get_type_description</service>
            <service>~/change_state</service>
            <service>~/get_available_states</service>
            <service>~/get_available_transitions</service>
            <service>~/get_state</service>
            <service>~/get_transition_graph</service>
          </services>
        </profile>
      </profiles>
    </enclave>
  </enclaves>
</policy>
