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
``backend``     keyframes, closures, optimization bookkeeping, save/load,   numpy, PyYAML
                the parameter table, the session driver
``msg_adapters`` (top-level package) ROS messages <-> numpy                 message types
``ros``         the rclpy node (glue), its worker thread, ``main``          rclpy
``bags``        bag I/O, replay (on the session driver), play, make_bag     rosbags
``tools``       ``optimize``, ``demo``                                      the above
==============  ==========================================================  ==============

``ros`` and ``bags`` are independent of each other.  Everything up to ``backend`` is
ROS-free: it loads no ``rclpy``, ``rosbags`` or message module, so the engine runs on a
laptop without ROS.  The modules at the package root (``optimize``, ``replay``, ``node``,
``play``, ``make_bag``, ``demo``) are thin entry points that keep the documented commands
(``python -m graph_slam_backend.<tool>``, ``ros2 run graph_slam_backend <tool>``).
Conventions are stated once, in :mod:`graph_slam_backend.geometry.conventions`.
"""

__version__ = "0.1.0"
