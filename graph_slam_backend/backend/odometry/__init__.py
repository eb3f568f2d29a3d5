"""The odometry intake: checks, fault guards and segments, keyframing, the stream watches."""
