"""Input checks: the one validator per kind of input and one enumeration of reasons (numpy only).

:mod:`.pose` checks ROS poses and stamps, :mod:`.covariance` ROS covariances, and
:class:`.reasons.Reason` names every rejection (the counter suffixes).
"""
