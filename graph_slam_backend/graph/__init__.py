"""The pose graph store: poses, edges, kinds, fixed subset, in growable arrays (numpy only)."""
