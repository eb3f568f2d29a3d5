"""Configuration of the graph SLAM back-end: the parameter table.

Every parameter of :class:`~graph_slam_backend.backend.facade.Backend` (and the few the ROS node
adds around it) is one field of :class:`BackendConfig`.  The field's default, its
description, its allowed values and the section it opens (for the generated parameters
file) live in one table (the dataclass field metadata), from which

* :meth:`BackendConfig.validate` checks every value (it runs on construction), raising
  :class:`ConfigError` with a message naming the parameter;
* :mod:`graph_slam_backend.backend.parameter_table` lists ``(name, default, description)``
  rows (``parameter_descriptors``), so the ROS node declares its parameters from the same
  table, and builds a configuration from a ``ros__parameters`` mapping
  (``config_from_parameters``).

The parameters-file side, :func:`config_from_yaml_dict`, :func:`load_config` (reading a ROS 2
parameters YAML file, ``{node_name or '/**': {ros__parameters: {...}}}``) and
:func:`parameters_yaml` (writing ``config/backend.yaml``), lives in
:mod:`graph_slam_backend.backend.parameters_file` (this module imports no ``yaml``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from graph_slam_backend.backend.config_values import (
    ConfigError,
    check_combinations,
    check_field,
    copy_value,
)
from graph_slam_backend.backend.config_values import declare as _param

__all__ = ["BackendConfig", "ConfigError"]

MODES = ("2d", "3d")
ODOMETRY_COVARIANCE_MODES = ("delta", "absolute", "fixed")
UNKNOWN_ODOMETRY_POLICIES = ("default", "reject")
UNKNOWN_LOOP_POLICIES = ("reject", "default")
OPTIMIZERS = ("auto", "incremental", "batch")
SOLVER_ALGORITHMS = ("auto", "gn", "lm")
RESUME_ODOMETRY_MODES = ("continue", "restart")
ODOMETRY_MESSAGE_TYPES = ("auto", "pose_with_covariance", "odometry")
#: Robust kernels of :mod:`graph_slam_backend.solver.kernels` (kept here: this module stays light).
KERNELS = ("none", "huber", "cauchy", "dcs")

@dataclass
class _StreamParameters:
    """The first part of the table: frames, problem, keyframes, odometry, closures, robustness.

    A base of :class:`BackendConfig` only so that the table stays readable in two classes;
    its fields come first in :func:`dataclasses.fields` (and in the parameters file).
    """

    map_frame: str = _param(
        "map", "Global frame of the optimized keyframe poses.", kind="frame", read_only=True,
        section="Frames (REP 105)",
    )
    odom_frame: str = _param(
        "odom", "Frame of the incoming odometry poses (header.frame_id).", kind="frame",
        read_only=True)
    base_frame: str = _param(
        "base_link",
        "Robot body frame (odometry child_frame_id, frame of loop closure measurements).",
        kind="frame", read_only=True,
    )
    mode: str = _param(
        "2d",
        "'2d': poses (x, y, theta), only the (x, y, yaw) part of inputs is used; "
        "'3d': full SE(3) poses.",
        choices=MODES, section="Problem", read_only=True,
    )
    planar_z_tolerance: float = _param(
        0.2,
        "mode '2d': warn once (and count odometry_out_of_plane) when an odometry pose is "
        "farther than this (m) along z from the first one: the input is 3D and is being "
        "flattened (use mode '3d'). .inf disables.",
        positive=True, allow_inf=True,
    )
    planar_z_drift: float = _param(
        0.01,
        "mode '2d': z distance (m) allowed on top of planar_z_tolerance per metre travelled "
        "in the plane, since odometry's z drifts with distance (lidar odometry on a flat "
        "floor: tenths of a metre over a hundred metres; a ramp climbs a metre in ten). 0: "
        "planar_z_tolerance alone.",
        minimum=0.0,
    )
    planar_tilt_tolerance: float = _param(
        0.15,
        "mode '2d': the same when an odometry orientation is tilted (roll / pitch) by more "
        "than this (rad) against the first one. .inf disables.",
        positive=True, allow_inf=True,
    )
    keyframe_distance: float = _param(
        0.5,
        "A new keyframe once the robot has moved at least this far (m) since the last "
        "keyframe. 0 makes every odometry message a keyframe; .inf disables.",
        minimum=0.0, allow_inf=True, section="Keyframes",
    )
    keyframe_angle: float = _param(
        0.35,
        "A new keyframe once the robot has turned at least this much (rad) since the last "
        "keyframe. 0 makes every odometry message a keyframe; values above pi disable.",
        minimum=0.0, allow_inf=True,
    )
    keyframe_time: float = _param(
        0.0,
        "A new keyframe once this much time (s) has passed since the last keyframe; "
        "0 disables the time criterion.",
        minimum=0.0,
    )
    odometry_covariance: str = _param(
        "delta",
        "Meaning of the odometry covariance: 'delta' = covariance of the motion since the "
        "previous message, in the body frame (compounded between keyframes); 'absolute' = "
        "covariance of the accumulated pose in the odom frame (relative covariance "
        "derived from the two keyframes' covariances); 'fixed' = ignored, "
        "odometry_stddev is used for every odometry edge.",
        choices=ODOMETRY_COVARIANCE_MODES, section="Odometry", read_only=True,
    )
    odometry_stddev: list[float] = _param(
        [0.05, 0.05, 0.05, 0.01, 0.01, 0.02],
        "Standard deviations (x, y, z [m], rot_x, rot_y, rot_z [rad]) of one odometry "
        "edge (keyframe to keyframe, body frame) for odometry_covariance 'fixed' and for "
        "messages with an all-zero (unknown) covariance.",
        length=6, positive=True,
    )
    unknown_covariance_odometry: str = _param(
        "default",
        "Odometry message with an all-zero covariance: 'default' = use odometry_stddev "
        "for the edge it belongs to (warned once); 'reject' = drop the message.",
        choices=UNKNOWN_ODOMETRY_POLICIES,
    )
    relative_covariance_floor: float = _param(
        1.0e-6,
        "odometry_covariance 'absolute': eigenvalue floor (variance) applied to the "
        "derived relative covariance so it stays positive definite.",
        positive=True,
    )
    odometry_history_seconds: float = _param(
        float("inf"),
        "Odometry kept for re-anchoring loop closures (s); .inf keeps the whole run (64 "
        "bytes a message in 3D). A finite value is a memory cap: a closure whose older "
        "stamp is older than this is rejected ('too_old') unless it is a keyframe stamp.",
        positive=True, allow_inf=True, read_only=True,
    )
    odometry_history_size: int = _param(
        0,
        "Maximum number of odometry messages kept for re-anchoring loop closures; 0 keeps "
        "every message (1 h of 50 Hz 3D odometry, 180000 messages, takes 16.8 MB). A "
        "positive value (>= 2) is a memory cap, as odometry_history_seconds.",
        minimum=0, read_only=True,
    )
    max_interpolation_gap: float = _param(
        0.5,
        "Longest time (s) between two consecutive odometry messages that a loop closure "
        "stamp is interpolated across; a closure stamp inside a longer gap (messages lost, "
        "the front-end paused, a restart) is rejected ('in_gap'). Stamps at a message or "
        "keyframe are always exact. .inf interpolates across any gap.",
        positive=True, allow_inf=True,
    )
    max_stamp_jump: float = _param(
        10.0,
        "Odometry stamp jump (s) beyond which a message is held instead of taken: more "
        "than this after the previous message (a clock glitch, a second publisher) or "
        "more than this before it (a clock reset). The jump is taken once "
        "stamp_jump_confirmations later messages follow on from the held one; a message "
        "that follows on from the previous clock drops it ('stamp_jump'). A confirmed "
        "backward jump starts a new trajectory segment. Smaller steps back are "
        "'out_of_order'.",
        positive=True, section="Odometry faults",
    )
    stamp_jump_confirmations: int = _param(
        3,
        "Messages that must follow on from a held stamp jump or an implausible step "
        "(teleport) before it is taken as real; until then they are held too.",
        minimum=1,
    )
    max_linear_speed: float = _param(
        30.0,
        "Fastest plausible odometry motion (m/s) between two messages (at least 0.05 s "
        "apart for this test); a faster step is an odometry fault: dropped as a spike "
        "('teleport') if the next messages contradict it, else a new trajectory segment "
        "starts at it (not chained through it). .inf disables.",
        positive=True, allow_inf=True,
    )
    max_angular_speed: float = _param(
        10.0,
        "Fastest plausible odometry rotation (rad/s) between two messages, as "
        "max_linear_speed. .inf disables.",
        positive=True, allow_inf=True,
    )
    max_step_mahalanobis: float = _param(
        200.0,
        "Largest plausible odometry step, in standard deviations of the message's own "
        "covariance (a lower bound of the Mahalanobis distance: translation length over "
        "the square root of the translational variances' sum, rotation angle likewise); "
        "a larger step is held as max_linear_speed's are, so a jump at a low odometry "
        "rate is caught where the speed limits are not. Keep it well above a normal "
        "step's (about 50 in 2D and 8 in 3D for make_bag's 10 Hz streams). Messages "
        "without a covariance are not tested. .inf disables.",
        positive=True, allow_inf=True,
    )
    segment_link_stddev: list[float] = _param(
        [100.0, 100.0, 100.0, 3.0, 3.0, 3.0],
        "Standard deviations (x, y, z [m], rot_x, rot_y, rot_z [rad]) of the very weak "
        "link that holds a new trajectory segment's first keyframe at the last trusted "
        "pose; loop closures between segments override it.",
        length=6, positive=True,
    )
    closure_queue_size: int = _param(
        100,
        "Loop closures whose newer stamp is ahead of the latest odometry wait in a queue "
        "of this size; further ones are rejected ('queue_full'). 0 disables waiting.",
        minimum=0, section="Loop closures",
    )
    unknown_covariance_loop: str = _param(
        "reject",
        "Loop closure with an all-zero covariance: 'reject' it, or use "
        "loop_default_stddev ('default').",
        choices=UNKNOWN_LOOP_POLICIES,
    )
    loop_default_stddev: list[float] = _param(
        [0.1, 0.1, 0.1, 0.05, 0.05, 0.05],
        "Standard deviations (x, y, z [m], rot_x, rot_y, rot_z [rad]) used for a loop "
        "closure with an all-zero covariance when unknown_covariance_loop is 'default'.",
        length=6, positive=True,
    )
    closure_future_seconds: float = _param(
        10.0,
        "A loop closure whose newer stamp is more than this far (s) ahead of the latest "
        "odometry is rejected ('future_stamp') instead of queued (queued ones too, when "
        "the odometry arrives); .inf lets any closure wait in the queue.",
        minimum=0.0, allow_inf=True,
    )
    rejected_closures_kept: int = _param(
        200,
        "Number of recent rejected loop closures remembered for visualization.",
        minimum=0,
    )
    loop_closure_kernel: str = _param(
        "dcs",
        "Robust kernel on loop closure edges: 'none' (least squares), 'huber', 'cauchy' or "
        "'dcs' (dynamic covariance scaling; down-weights closures the rest of the graph "
        "contradicts, so a few wrong closures do not bend the map).",
        choices=KERNELS, section="Robustness (wrong loop closures)",
    )
    loop_closure_kernel_width: float = _param(
        10.0,
        "Width of loop_closure_kernel: Huber delta and Cauchy c in Mahalanobis distance "
        "units (sqrt(e^T Omega e)), DCS phi in chi2 units (e^T Omega e). DCS ignores a "
        "closure when following it would cost more than about 3 phi in chi2, measured "
        "against the closure's and the map's uncertainty: phi = 1 also ignores (and the "
        "gate then removes) correct closures after a long loop unless the covariances are "
        "conservative; 10 closes such loops with calibrated covariances.",
        positive=True,
    )
    odometry_kernel: str = _param(
        "none",
        "Robust kernel on odometry edges (as loop_closure_kernel); odometry is normally "
        "trusted: 'none'.",
        choices=KERNELS,
    )
    odometry_kernel_width: float = _param(
        1.0,
        "Width of odometry_kernel (units as loop_closure_kernel_width).",
        positive=True,
    )
    loop_closure_max_error: float = _param(
        10.0,
        "Consistency gate: after an optimization, a loop closure added since the previous "
        "accepted optimization whose error normalized by its covariance, the Mahalanobis "
        "distance sqrt(e^T Omega e), exceeds this is removed from the graph "
        "('inconsistent') and the optimization is redone without it from the pre-run "
        "estimate. 0 disables the gate.",
        minimum=0.0, allow_inf=True,
    )
    loop_closure_group_window: int = _param(
        10,
        "Aliasing guard: a new loop closure that claims the same wrong place as a closure "
        "the consistency gate rejected within this many keyframes before it (its claimed "
        "pose within loop_closure_max_error of the rejected one's, and nearer to it than to "
        "any accepted closure of that window) is rejected as 'aliased' before the solve, so "
        "a group of mutually consistent wrong closures cannot win by number. Short: the "
        "odometry that carries a claim across the window must add little drift. 0 disables.",
        minimum=0,
    )
    loop_closure_verify: bool = _param(
        True,
        "Consistency gate: before removing a closure, test its innovation against the "
        "rest of the graph: its error at the optimum without it, under its covariance plus "
        "the map's uncertainty of its two keyframes (the rise of chi2 it would bring, to "
        "first order; same threshold), and keep it if it passes. A long loop's first "
        "closures are far off in their own covariance, never in this test (see "
        "graph_slam_backend.solver.innovation). false: the kernel's verdict alone.",
    )
    loop_closure_covariance_scale: str = _param(
        "auto",
        "Consistency gate and robust kernels: 'auto' measures how overconfident the "
        "stream's covariances are at the optimum (chi2 over its degrees of freedom, beyond "
        "what chance explains; never below 1) and judges errors in the covariances scaled "
        "by it, so a front-end stating half its errors loses no true closure "
        "(graph_slam_backend.backend.covariance_scale); 'stated': as the messages say.",
        choices=("auto", "stated"),
    )


@dataclass
class BackendConfig(_StreamParameters):
    """All back-end parameters, validated on construction.

    The fields are those of the stream part (:class:`_StreamParameters`) then those below
    (input limits, covariance limits, optimization, resume, ROS node).  Use
    :func:`dataclasses.replace` (or :meth:`replace`) to derive a modified configuration;
    it is validated again.  Lists are stored as lists of ``float`` so they map onto ROS
    ``double[]`` parameters.
    """

    max_translation: float = _param(
        1.0e6,
        "Largest accepted absolute value (m) of any translation component of an input "
        "pose (odometry pose, loop closure relative pose); larger ones are rejected "
        "('invalid_pose', detail 'translation_too_large').",
        positive=True, allow_inf=True, section="Input limits",
    )
    min_variance: float = _param(
        1.0e-9,
        "Smallest variance accepted when inverting a covariance into an information "
        "matrix: smaller (or zero) variances are raised to it, keeping the correlations.",
        positive=True, section="Covariance -> information limits",
    )
    max_variance: float = _param(
        1.0e6,
        "Largest variance kept when inverting a covariance: larger ones (e.g. the ROS "
        "'unused axis' values 1e9) are lowered to it, keeping the correlations.",
        positive=True,
    )
    solver_algorithm: str = _param(
        "auto", "Solver: 'auto', 'gn' (Gauss-Newton) or 'lm' (Levenberg-Marquardt).",
        choices=SOLVER_ALGORITHMS, section="Optimization",
    )
    max_iterations: int = _param(
        20, "Maximum solver iterations per (warm-started) optimization.", minimum=1
    )
    tick_max_iterations: int = _param(
        0,
        "Solver iterations per timer optimization while new keyframes or closures keep "
        "arriving (0: up to max_iterations). Not while the consistency gate has new closures "
        "to judge (it judges at a converged estimate). The estimate is refined to "
        "convergence (up to max_iterations) by the next timer optimization that finds "
        "nothing new, and by ~/optimize. Incremental optimizer: update rounds per tick (0: "
        "up to 2, the second only after a correction that spread far), gate or not.",
        minimum=0,
    )
    tick_relative_tolerance: float = _param(
        1e-3,
        "A timer optimization on new data stops once an iteration lowers chi2 by less than "
        "this fraction, or the next one is predicted to (1e-9: the solver's own precision "
        "at every tick). Streaming city10000 and sphere2500, 1e-3 left every tick's chi2 "
        "within 5e-6 of the converged value and made ticks about 20 % cheaper. The estimate "
        "is refined to 1e-9 by the next timer optimization that finds nothing new, and by "
        "~/optimize.",
        positive=True,
    )
    optimization_time_budget: float = _param(
        float("inf"),
        "Wall time (s) per timer optimization while new data keeps arriving: the solver "
        "stops after the iteration whose successor would end past it (at least one runs); "
        "not while the gate has new closures to judge; refined to convergence as for "
        "tick_max_iterations; the incremental optimizer's rounds too. .inf: no budget.",
        positive=True, allow_inf=True,
    )
    optimizer: str = _param(
        "auto", "Timer optimizations: 'incremental' (Bayes tree, iSAM2-style), 'batch', or "
        "'auto' (incremental when the compiled kernels are in use, else batch).",
        choices=OPTIMIZERS)
    relinearize_threshold: float = _param(
        0.1, "Incremental: a keyframe whose correction turns it by more than this (rad, a "
        "component) or moves it by more than 3x this (m) is relinearized.", positive=True)
    resume_odometry: str = _param(
        "continue",
        "After Backend.load: 'continue' = the odometry continues in the same odom frame "
        "as the saved run (the next message links to the saved last odometry pose); "
        "'restart' = the odometry frame restarted, the first message is taken to be at "
        "the last saved keyframe.",
        choices=RESUME_ODOMETRY_MODES, section="Resume (Backend.load)", read_only=True,
    )
    optimization_period: float = _param(
        1.0,
        "Node: seconds between optimizations when the graph has changed.",
        positive=True, section="ROS node",
    )
    publish_tf: bool = _param(True, "Node: broadcast the map -> odom transform.")
    graph_file: str = _param(
        "",
        "Node: g2o file of ~/save_graph and autosave (resume data beside it); if set and "
        "present at start-up, the node resumes from it. Empty: no resume, saves go to "
        "$ROS_HOME/graph_slam_backend/<node>.g2o (ROS_HOME unset: ~/.ros). A file there that "
        "is not a save of this back-end is never overwritten: saving stops with an error. "
        "Replay ignores it.",
        kind="path", read_only=True,
    )
    autosave_period: float = _param(
        0.0,
        "Node: seconds between automatic saves to graph_file (also saved at shutdown); "
        "0 disables autosave, else at least 1 s (a save rewrites the whole graph). Replay "
        "ignores it.",
        minimum=0.0,
    )
    reset_archives: int = _param(
        10,
        "Node: ~/reset first saves the map it clears to an archive beside graph_file (or the "
        "default file), <name>.<UTC time>.g2o with its resume data, that no later save "
        "touches; the newest this many archives are kept, older ones removed. Replay "
        "ignores it.",
        minimum=1, read_only=True,
    )
    odometry_timeout: float = _param(
        5.0,
        "Node: warn (throttled) when no odometry message arrived for this many seconds "
        "after the first one (steady clock); 0 disables the warning.",
        minimum=0.0,
    )
    odometry_message_type: str = _param(
        "auto",
        "Node: message type of the odometry topic: 'pose_with_covariance' "
        "(geometry_msgs/PoseWithCovarianceStamped), 'odometry' (nav_msgs/Odometry: pose, pose "
        "covariance, child_frame_id checked against base_frame), or 'auto' (the type of the "
        "publishers on the topic, re-checked every second while none is matched).",
        choices=ODOMETRY_MESSAGE_TYPES,
    )
    odometry_reliability: str = _param(
        "auto",
        "Node: reliability of the odometry subscription: 'reliable', 'best_effort' (matches "
        "reliable and best-effort publishers, but drops what arrives before it has matched "
        "a new publisher), or 'auto' (reliable until a best-effort publisher, e.g. with "
        "sensor-data QoS, is on the topic, best effort from then on).",
        choices=("auto", "reliable", "best_effort"),
    )
    corrected_pose_max_rate: float = _param(
        200.0,
        "Node: corrected_pose is published for every accepted odometry message, decimated to "
        "at most this rate (Hz, on the message stamps); .inf: every message.",
        positive=True, allow_inf=True,
    )
    tf_publish_period: float = _param(
        0.05,
        "Node: map_to_odom (and /tf) is republished this often (s, steady clock), also when "
        "odometry stops; 0 disables the periodic republication (then only on changes).",
        minimum=0.0,
    )
    transform_timeout: float = _param(
        0.2,
        "Node: map_to_odom is stamped this far (s) after the latest odometry stamp (plus the "
        "time since that message arrived), as slam_toolbox post-dates it, so that tf "
        "lookups at the current time succeed.",
        minimum=0.0,
    )

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Check every field.

        Raises
        ------
        ConfigError
            If a value has the wrong type or is out of range; the message names the field.
        """
        for f in dataclasses.fields(self):
            setattr(self, f.name, check_field(f, getattr(self, f.name)))
        check_combinations(self)

    @property
    def dim(self) -> int:
        """2 or 3, from :attr:`mode`."""
        return 2 if self.mode == "2d" else 3

    def replace(self, **changes: Any) -> BackendConfig:
        """Return a validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """Plain ``{name: value}`` (lists copied), e.g. for ``ros__parameters``."""
        return {f.name: copy_value(getattr(self, f.name)) for f in dataclasses.fields(self)}

