"""Files: g2o read/write and atomic, crash-safe writes (numpy only)."""
