"""Input checks: the one validator per kind of input and one enumeration of reasons (numpy only).

:mod:`.pose` checks ROS poses (per message and vectorised) and stamps, :mod:`.covariance`
ROS covariances (reference and 2D fast path), :class:`.reasons.Reason` names every
rejection (the counter suffixes) and :mod:`.errors` holds the exceptions that carry one.
"""
