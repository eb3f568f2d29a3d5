"""graph_slam_backend: the optimization back-end of a graph-based SLAM system.

Dependency rule
---------------
One folder per dependency tier; a module imports its own folder and the tiers below it,
never one above (``test/test_architecture.py`` reads every import and checks it):

==============  ==========================================================  ==============
tier            holds                                                       imports
==============  ==========================================================  ==============
``geometry``    SE(2) / SE(3), ``group(dim)``, ROS pose7 conversions        numpy
``validation``  the input checks and the one ``Reason`` enumeration         numpy
``noise``       covariance <-> information, ROS <-> g2o charts, transport   numpy
``graph``       the pose-graph store                                        numpy
``solver``      residuals, sparse system, Cholesky, GN/LM, kernels, gate    numpy, scipy
``io``          g2o files, atomic writes                                    numpy
``eval``        trajectory metrics, simulation, plots                       (matplotlib)
``params``      the parameter table, live/read-only sets, parameters files  numpy, PyYAML
``backend``     odometry intake, closure book, optimization cycle, keyframe numpy
                store, save/load (rooms ``odometry``, ``closures``,
                ``optimization``)
``session``     the driver node and replay share, output pacing             numpy
``msg_adapters`` (top-level package) ROS messages <-> numpy                 message types
``ros``         the rclpy node (glue), its worker thread, ``main``          rclpy
``bags``        bag I/O, replay (on the session driver), play, make_bag     rosbags
                (rooms ``bag_io``, ``replay``, ``simulated``)
``tools``       ``optimize``, ``demo``                                      the above
==============  ==========================================================  ==============

``ros`` and ``bags`` are independent of each other, as are ``session`` and
``msg_adapters``.  Everything up to ``session`` is
ROS-free: it loads no ``rclpy``, ``rosbags`` or message module, so the engine runs on a
laptop without ROS.  The modules at the package root (``optimize``, ``replay``, ``node``,
``play``, ``make_bag``, ``demo``) are thin entry points that keep the documented commands
(``python -m graph_slam_backend.<tool>``, ``ros2 run graph_slam_backend <tool>``).
Conventions are stated once, in :mod:`graph_slam_backend.geometry.conventions`.
"""

__version__ = "0.1.0"
