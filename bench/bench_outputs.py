"""What one publication of the graph costs the node: ``optimized_path`` and ``graph_markers``.

For maps of 1k to 100k keyframes (a 2D walk with 1.44 edges per keyframe, as the scale
bench's city walk has), times building the messages as objects and serializing them with
rclpy (what the node did) against the CDR bytes of ``msg_adapters.serialized`` (what it
does), best of ``--repeat``, and prints the sizes on the wire and the ratios.  Not a test;
numbers go to bench/README.md.

Usage: ``.venv/bin/python bench/bench_outputs.py [--sizes 1000 10000 100000] [--repeat 3]``
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from msg_adapters import (
    RclpyTypes,
    encode_marker_array,
    encode_path,
    make_marker_array,
    make_path,
)

EDGES_PER_KEYFRAME = 1.44


def _best(repeat: int, fn) -> tuple[float, int]:
    best, size = np.inf, 0
    for _ in range(repeat):
        start = time.perf_counter()
        size = len(fn())
        best = min(best, time.perf_counter() - start)
    return best, size


def _rows(types, n: int, repeat: int, rng: np.random.Generator) -> None:
    """Print the two rows of a map of ``n`` keyframes."""
    stamps = np.arange(n, dtype=np.int64) * 500_000_000 + 1_700_000_000 * 10**9
    poses = np.zeros((n, 7))
    poses[:, :2] = rng.normal(size=(n, 2)).cumsum(axis=0)
    poses[:, 6] = 1.0
    loops = int(n * (EDGES_PER_KEYFRAME - 1.0))
    graph = (poses[:, :3], rng.normal(size=(n - 1, 2, 3)), rng.normal(size=(loops, 2, 3)),
             rng.normal(size=(min(loops, 100), 2, 3)))
    stamp = int(stamps[-1])
    cases = {
        "Path": (lambda: types.serialize(make_path(types, stamp, "map", stamps, poses)),
                 lambda: encode_path(stamp, "map", stamps, poses)),
        "MarkerArray": (lambda: types.serialize(make_marker_array(types, stamp, "map", *graph)),
                        lambda: encode_marker_array(types, stamp, "map", *graph)),
    }
    for name, (objects, encoded) in cases.items():
        slow, size = _best(repeat, objects)
        fast, _ = _best(repeat, encoded)
        print(f"| {n} | {name} | {slow:.4f} | {fast:.4f} | {slow / fast:.0f}x | "
              f"{size / 1e6:.2f} |", flush=True)


def main() -> None:
    """Time both routes at each size and print a markdown table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", nargs="*", type=int, default=[1000, 10000, 100000])
    parser.add_argument("--repeat", type=int, default=3)
    args = parser.parse_args()
    types = RclpyTypes()
    rng = np.random.default_rng(0)
    print("| keyframes | message | objects + rclpy serialize [s] | CDR bytes [s] | ratio | "
          "size [MB] |")
    print("|---:|---|---:|---:|---:|---:|")
    for n in args.sizes:
        _rows(types, n, args.repeat, rng)


if __name__ == "__main__":
    main()
