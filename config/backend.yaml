# Parameters of the graph SLAM back-end (graph_slam_backend.backend.config).
# Every parameter is listed with its default. '/**' applies to any node; put the
# node's full name instead (e.g. '/graph_slam_backend:') to target one node.
# Offline: graph_slam_backend.backend.parameters_file.load_config(path, node_name=None).
/**:
  ros__parameters:

    # --- Frames (REP 105) -----------------------------------------------------------------
    # Global frame of the optimized keyframe poses. Read-only: fixed when the node starts (-p,
    # parameters file).
    map_frame: "map"
    # Frame of the incoming odometry poses (header.frame_id). Read-only: fixed when the node
    # starts (-p, parameters file).
    odom_frame: "odom"
    # Robot body frame (odometry child_frame_id, frame of loop closure measurements). Read-
    # only: fixed when the node starts (-p, parameters file).
    base_frame: "base_link"

    # --- Problem --------------------------------------------------------------------------
    # '2d': poses (x, y, theta), only the (x, y, yaw) part of inputs is used; '3d': full SE(3)
    # poses. One of: 2d, 3d. Read-only: fixed when the node starts (-p, parameters file).
    mode: "2d"
    # mode '2d': warn once (and count odometry_out_of_plane) when an odometry pose is farther
    # than this (m) along z from the first one: the input is 3D and is being flattened (use
    # mode '3d'). .inf disables.
    planar_z_tolerance: 0.2
    # mode '2d': z distance (m) allowed on top of planar_z_tolerance per metre travelled in
    # the plane, since odometry's z drifts with distance (lidar odometry on a flat floor:
    # tenths of a metre over a hundred metres; a ramp climbs a metre in ten). 0:
    # planar_z_tolerance alone.
    planar_z_drift: 0.01
    # mode '2d': the same when an odometry orientation is tilted (roll / pitch) by more than
    # this (rad) against the first one. .inf disables.
    planar_tilt_tolerance: 0.15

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
    # odometry edge. One of: delta, absolute, fixed. Read-only: fixed when the node starts
    # (-p, parameters file).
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
    # Odometry kept for re-anchoring loop closures (s); .inf keeps the whole run (64 bytes a
    # message in 3D). A finite value is a memory cap: a closure whose older stamp is older
    # than this is rejected ('too_old') unless it is a keyframe stamp. Read-only: fixed when
    # the node starts (-p, parameters file).
    odometry_history_seconds: .inf
    # Maximum number of odometry messages kept for re-anchoring loop closures; 0 keeps every
    # message (1 h of 50 Hz 3D odometry, 180000 messages, takes 16.8 MB). A positive value (>=
    # 2) is a memory cap, as odometry_history_seconds. Read-only: fixed when the node starts
    # (-p, parameters file).
    odometry_history_size: 0
    # Longest time (s) between two consecutive odometry messages that a loop closure stamp is
    # interpolated across; a closure stamp inside a longer gap (messages lost, the front-end
    # paused, a restart) is rejected ('in_gap'). Stamps at a message or keyframe are always
    # exact. .inf interpolates across any gap.
    max_interpolation_gap: 0.5

    # --- Odometry faults ------------------------------------------------------------------
    # Odometry stamp jump (s) beyond which a message is held instead of taken: more than this
    # after the previous message (a clock glitch, a second publisher) or more than this before
    # it (a clock reset). The jump is taken once stamp_jump_confirmations later messages
    # follow on from the held one; a message that follows on from the previous clock drops it
    # ('stamp_jump'). A confirmed backward jump starts a new trajectory segment. Smaller steps
    # back are 'out_of_order'.
    max_stamp_jump: 10.0
    # Messages that must follow on from a held stamp jump or an implausible step (teleport)
    # before it is taken as real; until then they are held too.
    stamp_jump_confirmations: 3
    # Fastest plausible odometry motion (m/s) between two messages (at least 0.05 s apart for
    # this test); a faster step is an odometry fault: dropped as a spike ('teleport') if the
    # next messages contradict it, else a new trajectory segment starts at it (not chained
    # through it). .inf disables.
    max_linear_speed: 30.0
    # Fastest plausible odometry rotation (rad/s) between two messages, as max_linear_speed.
    # .inf disables.
    max_angular_speed: 10.0
    # Largest plausible odometry step, in standard deviations of the message's own covariance
    # (a lower bound of the Mahalanobis distance: translation length over the square root of
    # the translational variances' sum, rotation angle likewise); a larger step is held as
    # max_linear_speed's are, so a jump at a low odometry rate is caught where the speed
    # limits are not. Keep it well above a normal step's (about 50 in 2D and 8 in 3D for
    # make_bag's 10 Hz streams). Messages without a covariance are not tested. .inf disables.
    max_step_mahalanobis: 200.0
    # Standard deviations (x, y, z [m], rot_x, rot_y, rot_z [rad]) of the very weak link that
    # holds a new trajectory segment's first keyframe at the last trusted pose; loop closures
    # between segments override it.
    segment_link_stddev: [100.0, 100.0, 100.0, 3.0, 3.0, 3.0]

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
    # Aliasing guard: a new loop closure that claims the same wrong place as a closure the
    # consistency gate rejected within this many keyframes before it (its claimed pose within
    # loop_closure_max_error of the rejected one's, and nearer to it than to any accepted
    # closure of that window) is rejected as 'aliased' before the solve, so a group of
    # mutually consistent wrong closures cannot win by number. Short: the odometry that
    # carries a claim across the window must add little drift. 0 disables.
    loop_closure_group_window: 10
    # Consistency gate: before removing a closure, test its innovation against the rest of the
    # graph: its error at the optimum without it, under its covariance plus the map's
    # uncertainty of its two keyframes (the rise of chi2 it would bring, to first order; same
    # threshold), and keep it if it passes. A long loop's first closures are far off in their
    # own covariance, never in this test (see graph_slam_backend.solver.innovation). false:
    # the kernel's verdict alone.
    loop_closure_verify: true
    # Consistency gate and robust kernels: 'auto' measures how overconfident the stream's
    # covariances are at the optimum (chi2 over its degrees of freedom, beyond what chance
    # explains; never below 1) and judges errors in the covariances scaled by it, so a front-
    # end stating half its errors loses no true closure
    # (graph_slam_backend.backend.covariance_scale); 'stated': as the messages say. One of:
    # auto, stated.
    loop_closure_covariance_scale: "auto"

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
    # Solver iterations per timer optimization while new keyframes or closures keep arriving
    # (0: up to max_iterations). Not while the consistency gate has new closures to judge (it
    # judges at a converged estimate). The estimate is refined to convergence (up to
    # max_iterations) by the next timer optimization that finds nothing new, and by
    # ~/optimize. Incremental optimizer: update rounds per tick (0: up to 2, the second only
    # after a correction that spread far), gate or not.
    tick_max_iterations: 0
    # A timer optimization on new data stops once an iteration lowers chi2 by less than this
    # fraction, or the next one is predicted to (1e-9: the solver's own precision at every
    # tick). Streaming city10000 and sphere2500, 1e-3 left every tick's chi2 within 5e-6 of
    # the converged value and made ticks about 20 % cheaper. The estimate is refined to 1e-9
    # by the next timer optimization that finds nothing new, and by ~/optimize.
    tick_relative_tolerance: 0.001
    # Wall time (s) per timer optimization while new data keeps arriving: the solver stops
    # after the iteration whose successor would end past it (at least one runs); not while the
    # gate has new closures to judge; refined to convergence as for tick_max_iterations; the
    # incremental optimizer's rounds too. .inf: no budget.
    optimization_time_budget: .inf
    # Timer optimizations: 'incremental' (Bayes tree, iSAM2-style), 'batch', or 'auto'
    # (incremental when the compiled kernels are in use, else batch). One of: auto,
    # incremental, batch.
    optimizer: "auto"
    # Incremental: a keyframe whose correction turns it by more than this (rad, a component)
    # or moves it by more than 3x this (m) is relinearized.
    relinearize_threshold: 0.1

    # --- Resume (Backend.load) ------------------------------------------------------------
    # After Backend.load: 'continue' = the odometry continues in the same odom frame as the
    # saved run (the next message links to the saved last odometry pose); 'restart' = the
    # odometry frame restarted, the first message is taken to be at the last saved keyframe.
    # One of: continue, restart. Read-only: fixed when the node starts (-p, parameters file).
    resume_odometry: "continue"

    # --- ROS node -------------------------------------------------------------------------
    # Node: seconds between optimizations when the graph has changed.
    optimization_period: 1.0
    # Node: broadcast the map -> odom transform.
    publish_tf: true
    # Node: g2o file of ~/save_graph and autosave (resume data beside it); if set and present
    # at start-up, the node resumes from it. Empty: no resume, saves go to
    # $ROS_HOME/graph_slam_backend/<node>.g2o (ROS_HOME unset: ~/.ros). A file there that is
    # not a save of this back-end is never overwritten: saving stops with an error. Replay
    # ignores it. Read-only: fixed when the node starts (-p, parameters file).
    graph_file: ""
    # Node: seconds between automatic saves to graph_file (also saved at shutdown); 0 disables
    # autosave, else at least 1 s (a save rewrites the whole graph). Replay ignores it.
    autosave_period: 0.0
    # Node: ~/reset first saves the map it clears to an archive beside graph_file (or the
    # default file), <name>.<UTC time>.g2o with its resume data, that no later save touches;
    # the newest this many archives are kept, older ones removed. Replay ignores it. Read-
    # only: fixed when the node starts (-p, parameters file).
    reset_archives: 10
    # Node: warn (throttled) when no odometry message arrived for this many seconds after the
    # first one (steady clock); 0 disables the warning.
    odometry_timeout: 5.0
    # Node: message type of the odometry topic: 'pose_with_covariance'
    # (geometry_msgs/PoseWithCovarianceStamped), 'odometry' (nav_msgs/Odometry: pose, pose
    # covariance, child_frame_id checked against base_frame), or 'auto' (the type of the
    # publishers on the topic, re-checked every second while none is matched). One of: auto,
    # pose_with_covariance, odometry.
    odometry_message_type: "auto"
    # Node: reliability of the odometry subscription: 'reliable', 'best_effort' (matches
    # reliable and best-effort publishers, but drops what arrives before it has matched a new
    # publisher), or 'auto' (reliable until a best-effort publisher, e.g. with sensor-data
    # QoS, is on the topic, best effort from then on). One of: auto, reliable, best_effort.
    odometry_reliability: "auto"
    # Node: corrected_pose is published for every accepted odometry message, decimated to at
    # most this rate (Hz, on the message stamps); .inf: every message.
    corrected_pose_max_rate: 200.0
    # Node: map_to_odom (and /tf) is republished this often (s, steady clock), also when
    # odometry stops; 0 disables the periodic republication (then only on changes).
    tf_publish_period: 0.05
    # Node: map_to_odom is stamped this far (s) after the latest odometry stamp (plus the time
    # since that message arrived), as slam_toolbox post-dates it, so that tf lookups at the
    # current time succeed.
    transform_timeout: 0.2
