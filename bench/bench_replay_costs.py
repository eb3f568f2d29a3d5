"""Benchmark: what a ``replay`` process costs end to end (not a test; CI never runs it).

``python bench/bench_replay_costs.py [--repeat 3] [--short-duration 120] [--short-rate 10]
[--long-duration 3600] [--long-rate 20] [--skip-long] [--long-outputs] [--keep DIR]
[--json FILE]``

Makes its bags with the documented command (``python -m graph_slam_backend.make_bag
--simulate manhattan --duration D --rate R -o DIR/bag --write-params DIR/params.yaml``),
then times, each as the best of ``--repeat`` runs of one ``time.perf_counter()`` interval
around a child process (the process wall time a user waits for):

1. the short bag (default 120 s at 10 Hz) replayed by ``python -m graph_slam_backend.replay
   BAG --params PARAMS --out DIR --overwrite --quiet`` with every output, without the PNG
   (``--no-png``), without the output bag (``--no-bag``) and with neither; beside each,
   the solver's own time from the run's ``summary.json`` (``optimization.run_ms.total_ms``,
   snapshot to applied result) and the rest of the process time above it (target: at most 2 s
   with every output), and the CPU time (user + system) of the process and its children
   (the PNG worker, which overlaps the replay on another core when one is free).  Once more
   with ``GRAPH_SLAM_BACKEND_KERNELS=numpy`` (no compiled loops);
2. the fixed costs of such a process, each in a child process of its own: the interpreter,
   the import of the replay module, the compiled loops imported and chosen,
   the rosbags Jazzy typestore, matplotlib's import and one PNG drawn;
3. the long bag (default 1 h at 20 Hz, the parameters file's ``optimization_period`` set
   beyond the bag, so no timer ticks: one final optimization) replayed without the output
   bag and the PNG, messages per second of process wall time (every message read, and the
   odometry alone), beside a bare ``rosbags`` read + ``deserialize_cdr`` of every message of
   the same bag, twice: in this process (the read alone) and as a child process of its own
   (:data:`BARE_PROCESS`: the interpreter, rosbags' import and the Jazzy typestore too,
   timed as the replay, the two alternated), with both ratios (target: at least half the
   bare rate).  ``--long-outputs`` adds one replay of it with every output.

BLAS is capped at one thread here and in the child processes (another process may be
running on the other core).  The markdown report goes to stdout, progress to stderr.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from graph_slam_backend.solver.blas_threads import limit_blas_threads  # noqa: E402

#: What limit_blas_threads did (before numpy loads; the child processes inherit the caps).
BLAS_THREADS = limit_blas_threads(1)
PYTHON = sys.executable
KERNELS = "GRAPH_SLAM_BACKEND_KERNELS"

#: The short bag's variants: label, replay options.
VARIANTS = (
    ("every output (bag + PNG)", []),
    ("no PNG", ["--no-png"]),
    ("no output bag", ["--no-bag"]),
    ("no bag, no PNG", ["--no-bag", "--no-png"]),
)

#: Fixed costs: label, code run by ``python -c``.
FIXED = (
    ("interpreter (`python -c pass`)", "pass"),
    ("import numpy", "import numpy"),
    ("import the replay module", "import graph_slam_backend.bags.replay.replay"),
    ("replay module + compiled loops chosen",
     "import graph_slam_backend.bags.replay.replay\n"
     "from graph_slam_backend.solver.kernel_dispatch import compiled\n"
     "compiled()"),
    ("rosbags Jazzy typestore",
     "from graph_slam_backend.bags.bag_io.typestore import jazzy_typestore; jazzy_typestore()"),
    ("matplotlib import + one PNG",
     "import numpy as np\n"
     "from graph_slam_backend.eval.plotting import plot_trajectory\n"
     "xy = np.cumsum(np.random.default_rng(0).normal(size=(121, 2)), 0)\n"
     "plot_trajectory({png!r}, xy, xy + 0.1, np.array([[0, 50]]), None, xy, title='t')"),
)


def _log(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def _env(kernels: str | None = None) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO), env.get("PYTHONPATH")]))
    if kernels:
        env[KERNELS] = kernels
    return env


def _cpu_of_children() -> float:
    """User + system CPU time (s) of the waited-for child processes and their children."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _timed(cmd: list[str], env: dict[str, str], cpu: list[float] | None = None) -> float:
    """Run ``cmd`` to the end; return its wall time (s). Raises if it fails.

    ``cpu``: the CPU time of the process and of its children (the PNG worker) is
    appended to it.
    """
    c0 = _cpu_of_children()
    t0 = time.perf_counter()
    done = subprocess.run(cmd, env=env, cwd=REPO, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True, check=False)
    seconds = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}): {done.stderr[-2000:]}")
    if cpu is not None:
        cpu.append(_cpu_of_children() - c0)
    return seconds


def make_bag(folder: Path, duration: float, rate: float, no_ticks: bool = False) -> dict:
    """Make a simulated bag with ``make_bag`` (kept when it is there); return its paths."""
    bag, params = folder / "bag", folder / "params.yaml"
    if not (bag / "metadata.yaml").exists():
        shutil.rmtree(bag, ignore_errors=True)
        _log(f"making {bag} ({duration:g} s at {rate:g} Hz) ...")
        subprocess.run([PYTHON, "-m", "graph_slam_backend.make_bag", "--simulate", "manhattan",
                        "--duration", f"{duration:g}", "--rate", f"{rate:g}", "-o", str(bag),
                        "--write-params", str(params)], env=_env(), cwd=REPO, check=True,
                       stdout=subprocess.DEVNULL)
    if no_ticks:  # the timer beyond the bag: only the final optimization runs
        text = params.read_text()
        text, n = re.subn(r"(?m)^(\s*optimization_period:).*$",
                          rf"\g<1> {10.0 * duration + 1.0:.1f}", text)
        if n != 1:
            raise RuntimeError(f"{params}: no optimization_period line to change")
        params = folder / "params_no_ticks.yaml"
        params.write_text(text)
    return {"bag": bag, "params": params}


def replay_runs(bag: dict, out: Path, options: list[str], repeat: int,
                kernels: str | None = None) -> dict:
    """Best of ``repeat`` replay processes: process wall time and the run's summary."""
    cmd = [PYTHON, "-m", "graph_slam_backend.replay", str(bag["bag"]), "--params",
           str(bag["params"]), "--out", str(out), "--overwrite", "--quiet", *options]
    best = None
    for _ in range(max(1, repeat)):
        cpu: list[float] = []
        seconds = _timed(cmd, _env(kernels), cpu)
        summary = json.loads((out / "summary.json").read_text())
        if best is None or seconds < best["process_s"]:
            best = {"process_s": seconds, "summary": summary, "cpu_s": cpu[0]}
    s = best["summary"]
    solver_s = s["optimization"]["run_ms"]["total_ms"] / 1e3
    return {
        "process_s": best["process_s"],
        "process_cpu_s": best["cpu_s"],
        "solver_s": solver_s,
        "above_solver_s": best["process_s"] - solver_s,
        "replay_wall_s": s["timing"]["wall_s"],
        "outputs_s": s["timing"]["outputs_s"],
        "ingest_s": s["timing"]["ingest_s"],
        "messages": s["messages_read"]["total"],
        "odometry_messages": s["messages_read"].get("odometry", 0),
        "optimizations": s["optimization"]["runs"],
    }


def fixed_costs(repeat: int, work: Path) -> dict[str, float]:
    """Best-of-``repeat`` wall time of each :data:`FIXED` child process."""
    out = {}
    for label, code in FIXED:
        code = code.format(png=str(work / "fixed.png"))
        out[label] = min(_timed([PYTHON, "-c", code], _env()) for _ in range(max(1, repeat)))
        _log(f"  {label}: {out[label]:.2f} s")
    return out


#: The bare read as a process of its own: the interpreter, rosbags' import, the Jazzy
#: typestore, every message read and ``deserialize_cdr``-ed (what a replay process pays at
#: the least); prints the message count.
BARE_PROCESS = (
    "import sys\n"
    "from rosbags.rosbag2 import Reader\n"
    "from rosbags.typesys import Stores, get_typestore\n"
    "store = get_typestore(Stores.ROS2_JAZZY)\n"
    "n = 0\n"
    "with Reader(sys.argv[1]) as reader:\n"
    "    for conn, _, data in reader.messages():\n"
    "        store.deserialize_cdr(data, conn.msgtype)\n"
    "        n += 1\n"
    "print(n)\n"
)


def bare_process(bag: Path, repeat: int) -> dict:
    """Best of ``repeat``: :data:`BARE_PROCESS` as a child process, timed as a replay."""
    cmd = [PYTHON, "-c", BARE_PROCESS, str(bag)]
    n = int(subprocess.run(cmd, env=_env(), cwd=REPO, check=True, capture_output=True,
                           text=True).stdout.split()[-1])
    seconds = min(_timed(cmd, _env()) for _ in range(max(1, repeat)))
    return {"messages": n, "seconds": seconds, "messages_per_s": n / seconds}


def bare_read(bag: Path, repeat: int) -> dict:
    """Best of ``repeat``: rosbags' reader over every message, each ``deserialize_cdr``-ed."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    best = None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        n = 0
        with Reader(bag) as reader:
            for conn, _, data in reader.messages():
                store.deserialize_cdr(data, conn.msgtype)
                n += 1
        seconds = time.perf_counter() - t0
        best = seconds if best is None else min(best, seconds)
    return {"messages": n, "seconds": best, "messages_per_s": n / best}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="runs per timing (best kept)")
    parser.add_argument("--short-duration", type=float, default=120.0, metavar="S")
    parser.add_argument("--short-rate", type=float, default=10.0, metavar="HZ")
    parser.add_argument("--long-duration", type=float, default=3600.0, metavar="S")
    parser.add_argument("--long-rate", type=float, default=20.0, metavar="HZ")
    parser.add_argument("--skip-long", action="store_true", help="no long bag")
    parser.add_argument("--long-outputs", action="store_true",
                        help="also replay the long bag once with every output (minutes)")
    parser.add_argument("--keep", metavar="DIR", help="keep (and reuse) the bags in DIR")
    parser.add_argument("--json", metavar="FILE", help="also write the numbers as JSON")
    args = parser.parse_args(argv)

    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="bench_costs_"))
    work.mkdir(parents=True, exist_ok=True)
    report: dict = {"python": platform.python_version(), "machine": platform.machine(),
                    "blas": BLAS_THREADS, "repeat": args.repeat}

    short = make_bag(work / "short", args.short_duration, args.short_rate)
    report["short"] = {"duration_s": args.short_duration, "rate_hz": args.short_rate,
                       "variants": {}}
    for kernels in (None, "numpy"):
        for label, options in VARIANTS if kernels is None else VARIANTS[::3]:
            name = label if kernels is None else f"{label}, {KERNELS}=numpy"
            _log(f"short bag, {name} ...")
            report["short"]["variants"][name] = replay_runs(
                short, work / "short" / "out", options, args.repeat, kernels)
    _log("fixed costs ...")
    report["fixed"] = fixed_costs(args.repeat, work)

    if not args.skip_long:
        long = make_bag(work / "long", args.long_duration, args.long_rate, no_ticks=True)
        _log("long bag: bare rosbags read + deserialize, in process ...")
        report["long"] = {"duration_s": args.long_duration, "rate_hz": args.long_rate,
                          "bare": bare_read(long["bag"], args.repeat), "replay": {}}
        runs = [("no bag, no PNG", ["--no-bag", "--no-png"], args.repeat)]
        if args.long_outputs:
            runs.append(("every output (bag + PNG)", [], 1))
        # the bare process and the replay alternated, one run of each at a time
        bare, replays = [], {label: [] for label, _, _ in runs}
        for _ in range(max(1, args.repeat)):
            _log("long bag: bare read as a process ...")
            bare.append(bare_process(long["bag"], 1))
            for label, options, repeat in runs:
                if len(replays[label]) < repeat:
                    _log(f"long bag, replay, {label} ...")
                    replays[label].append(replay_runs(long, work / "long" / "out", options, 1))
        report["long"]["bare_process"] = min(bare, key=lambda b: b["seconds"])
        for label, done in replays.items():
            report["long"]["replay"][label] = min(done, key=lambda v: v["process_s"])
    print(render(report))
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2, default=str) + "\n")
    if not args.keep:
        _log(f"(bags and outputs in {work}; pass --keep DIR to choose the place)")
    return 0


def render(r: dict) -> str:
    """Markdown report."""
    s = r["short"]
    first = next(iter(s["variants"].values()))
    lines = [
        "# Replay process costs",
        "",
        f"Python {r['python']} ({r['machine']}); {r['blas']}; best of {r['repeat']}.",
        "",
        f"## Short bag: {s['duration_s']:g} s at {s['rate_hz']:g} Hz "
        f"({first['odometry_messages']} odometry messages, {first['messages']} in all, "
        f"{first['optimizations']} optimizations)",
        "",
        "| replay | process wall | solver (run_ms.total) | above the solver | in-run outputs "
        "| in-run ingest | process CPU (+ PNG worker) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for label, v in s["variants"].items():
        lines.append(f"| {label} | {v['process_s']:.2f} s | {v['solver_s']:.2f} s | "
                     f"{v['above_solver_s']:.2f} s | {v['outputs_s']:.2f} s | "
                     f"{v['ingest_s']:.2f} s | {v.get('process_cpu_s', float('nan')):.2f} s |")
    lines += ["", "Fixed costs, each a process of its own (wall time):", "",
              "| process | wall |", "|---|---:|"]
    lines += [f"| {label} | {sec:.2f} s |" for label, sec in r["fixed"].items()]
    if "long" in r:
        g, b = r["long"], r["long"]["bare"]
        p = g.get("bare_process", b)
        lines += [
            "",
            f"## Long bag: {g['duration_s']:g} s at {g['rate_hz']:g} Hz, no timer ticks",
            "",
            "| what | wall | messages/s | odometry messages/s | vs bare in process "
            "| vs bare process |",
            "|---|---:|---:|---:|---:|---:|",
            f"| bare rosbags read + deserialize_cdr, in process ({b['messages']} messages) | "
            f"{b['seconds']:.2f} s | {b['messages_per_s']:,.0f} | | 1.00 | "
            f"{b['messages_per_s'] / p['messages_per_s']:.2f} |",
            f"| the same bare read as a process of its own (interpreter, imports, typestore) | "
            f"{p['seconds']:.2f} s | {p['messages_per_s']:,.0f} | | "
            f"{p['messages_per_s'] / b['messages_per_s']:.2f} | 1.00 |",
        ]
        for label, v in g["replay"].items():
            rate = v["messages"] / v["process_s"]
            lines.append(
                f"| replay process, {label} (solver {v['solver_s']:.2f} s, CPU "
                f"{v['process_cpu_s']:.2f} s) | {v['process_s']:.2f} s | {rate:,.0f} | "
                f"{v['odometry_messages'] / v['process_s']:,.0f} | "
                f"{rate / b['messages_per_s']:.2f} | {rate / p['messages_per_s']:.2f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
