"""The loop-closure book: clock epochs, anchoring, direction, held closures, closures of a run."""
