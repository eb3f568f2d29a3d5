# Parameters of the graph SLAM back-end (graph_slam_backend.backend.config).
# Every parameter is listed with its default. '/**' applies to any node name; put
# the node's name instead (e.g. 'graph_slam_backend:') to target one node.
# Offline: graph_slam_backend.backend.parameters_file.load_config(path, node_name=None).
/**:
  ros__parameters:

    # --- Frames (REP 105) -----------------------------------------------------------------
    # Global frame of the optimized keyframe poses.
    map_frame: "map"
    # Frame of the incoming odometry poses (header.frame_id).
    odom_frame: "odom"
    # Robot body frame (odometry child_frame_id, frame of loop closure measurements).
    base_frame: "base_link"

    # --- Problem --------------------------------------------------------------------------
    # '2d': poses (x, y, theta), only the (x, y, yaw) part of inputs is used; '3d': full SE(3)
    # poses. One of: 2d, 3d.
    mode: "2d"

    # --- Keyframes ------------------------------------------------------------------------
    # A new keyframe once the robot has moved at least this far (m) since the last keyframe. 0
    # makes every odometry message a keyframe; .inf disables.
    keyframe_distance: 0.5
    # A new keyframe once the robot has turned at least this much (rad) since the last
    # keyframe. 0 makes every odometry message a keyframe; values above pi disable.
    keyframe_angle: 0.35
    # A new keyframe once this much time (s) has passed since the last keyframe; 0 disables
    # the time criterion.
    keyframe_time: 0.0

    # --- Odometry -------------------------------------------------------------------------
    # Meaning of the odometry covariance: 'delta' = covariance of the motion since the
    # previous message, in the body frame (compounded between keyframes); 'absolute' =
    # covariance of the accumulated pose in the odom frame (relative covariance derived from
    # the two keyframes' covariances); 'fixed' = ignored, odometry_stddev is used for every
    # odometry edge. One of: delta, absolute, fixed.
    odometry_covariance: "delta"
    # Standard deviations (x, y, z [m], rot_x, rot_y, rot_z [rad]) of one odometry edge
    # (keyframe to keyframe, body frame) for odometry_covariance 'fixed' and for messages with
    # an all-zero (unknown) covariance.
    odometry_stddev: [0.05, 0.05, 0.05, 0.01, 0.01, 0.02]
    # Odometry message with an all-zero covariance: 'default' = use odometry_stddev for the
    # edge it belongs to (warned once); 'reject' = drop the message. One of: default, reject.
    unknown_covariance_odometry: "default"
    # odometry_covariance 'absolute': eigenvalue floor (variance) applied to the derived
    # relative covariance so it stays positive definite.
    relative_covariance_floor: 1.0e-06
    # Odometry kept for re-anchoring loop closures (s); a closure whose older stamp is older
    # than this is rejected (unless it is exactly a keyframe stamp).
    odometry_history_seconds: 120.0
    # Maximum number of odometry messages kept for re-anchoring loop closures.
    odometry_history_size: 20000

    # --- Loop closures --------------------------------------------------------------------
    # Loop closures whose newer stamp is ahead of the latest odometry wait in a queue of this
    # size; further ones are rejected ('queue_full'). 0 disables waiting.
    closure_queue_size: 100
    # Loop closure with an all-zero covariance: 'reject' it, or use loop_default_stddev
    # ('default'). One of: reject, default.
    unknown_covariance_loop: "reject"
    # Standard deviations (x, y, z [m], rot_x, rot_y, rot_z [rad]) used for a loop closure
    # with an all-zero covariance when unknown_covariance_loop is 'default'.
    loop_default_stddev: [0.1, 0.1, 0.1, 0.05, 0.05, 0.05]
    # A loop closure whose newer stamp is more than this far (s) ahead of the latest odometry
    # is rejected ('future_stamp') instead of queued (queued ones too, when the odometry
    # arrives); .inf lets any closure wait in the queue.
    closure_future_seconds: 10.0
    # Number of recent rejected loop closures remembered for visualization.
    rejected_closures_kept: 200

    # --- Robustness (wrong loop closures) -------------------------------------------------
    # Robust kernel on loop closure edges: 'none' (least squares), 'huber', 'cauchy' or 'dcs'
    # (dynamic covariance scaling; down-weights closures the rest of the graph contradicts, so
    # a few wrong closures do not bend the map). One of: none, huber, cauchy, dcs.
    loop_closure_kernel: "dcs"
    # Width of loop_closure_kernel: Huber delta and Cauchy c in Mahalanobis distance units
    # (sqrt(e^T Omega e)), DCS phi in chi2 units (e^T Omega e). DCS ignores a closure when
    # following it would cost more than about 3 phi in chi2, measured against the closure's
    # and the map's uncertainty: phi = 1 also ignores (and the gate then removes) correct
    # closures after a long loop unless the covariances are conservative; 10 closes such loops
    # with calibrated covariances.
    loop_closure_kernel_width: 10.0
    # Robust kernel on odometry edges (as loop_closure_kernel); odometry is normally trusted:
    # 'none'. One of: none, huber, cauchy, dcs.
    odometry_kernel: "none"
    # Width of odometry_kernel (units as loop_closure_kernel_width).
    odometry_kernel_width: 1.0
    # Consistency gate: after an optimization, a loop closure added since the previous
    # accepted optimization whose error normalized by its covariance, the Mahalanobis distance
    # sqrt(e^T Omega e), exceeds this is removed from the graph ('inconsistent') and the
    # optimization is redone without it from the pre-run estimate. 0 disables the gate.
    loop_closure_max_error: 10.0
    # Consistency gate: before removing a closure, test it again at full weight against the
    # rest of the graph (its innovation under its covariance plus the graph's uncertainty,
    # same threshold) and keep it if it passes. Helps close long loops when covariances are
    # calibrated; admits wrong closures that the map's uncertainty cannot yet refute (see
    # graph_slam_backend.solver.consistency).
    loop_closure_verify: false

    # --- Input limits ---------------------------------------------------------------------
    # Largest accepted absolute value (m) of any translation component of an input pose
    # (odometry pose, loop closure relative pose); larger ones are rejected ('invalid_pose',
    # detail 'translation_too_large').
    max_translation: 1000000.0

    # --- Covariance -> information limits -------------------------------------------------
    # Smallest variance accepted when inverting a covariance into an information matrix:
    # smaller (or zero) variances are raised to it, keeping the correlations.
    min_variance: 1.0e-09
    # Largest variance kept when inverting a covariance: larger ones (e.g. the ROS 'unused
    # axis' values 1e9) are lowered to it, keeping the correlations.
    max_variance: 1000000.0

    # --- Optimization ---------------------------------------------------------------------
    # Solver: 'auto', 'gn' (Gauss-Newton) or 'lm' (Levenberg-Marquardt). One of: auto, gn, lm.
    solver_algorithm: "auto"
    # Maximum solver iterations per (warm-started) optimization.
    max_iterations: 20

    # --- Resume (Backend.load) ------------------------------------------------------------
    # After Backend.load: 'continue' = the odometry continues in the same odom frame as the
    # saved run (the next message links to the saved last odometry pose); 'restart' = the
    # odometry frame restarted, the first message is taken to be at the last saved keyframe.
    # One of: continue, restart.
    resume_odometry: "continue"

    # --- ROS node -------------------------------------------------------------------------
    # Node: seconds between optimizations when the graph has changed.
    optimization_period: 1.0
    # Node: broadcast the map -> odom transform.
    publish_tf: true
    # Node: g2o file written by ~/save_graph (resume data next to it, <file>.json). If set and
    # present at start-up, the node resumes from it. Empty: saving is disabled. Replay ignores
    # it.
    graph_file: ""
    # Node: seconds between automatic saves to graph_file (also saved at shutdown); 0 disables
    # autosave. Replay ignores it.
    autosave_period: 0.0
