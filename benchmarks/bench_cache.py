#!/usr/bin/env python3
"""What JAX's persistent compilation cache buys a second CLI run: time, programs, cache hits.

    python benchmarks/bench_cache.py                              # lpvjax fit, the demo campaign
    python benchmarks/bench_cache.py --command validate
    python benchmarks/bench_cache.py --refine                     # lpvjax fit --refine
    python benchmarks/bench_cache.py --command demo
    python benchmarks/bench_cache.py --campaign ../shared/data/plett_a123 --repeats 2

Each repeat makes an empty cache folder (``LPVJAX_CACHE_DIR``) and runs the same ``lpvjax``
command twice in fresh processes: the first compiles and fills the cache, the second reads it.
Per run it prints the process wall time, the import time of ``lpvjax.cli``, the command's own
time, the programs JAX sent to the cache (``/jax/compilation_cache/compile_requests_use_cache``),
the hits among them, the XLA compile-or-load time and the tracing and lowering times (JAX's
monitoring events).  ``demo`` starts a second process for its discrepancy stage, whose programs
are not counted (its time is in the wall time).  A program that holds a host callback is never
written to the cache (JAX cannot serialise it): it shows as a miss on the second run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: Run inside the child: count JAX's monitoring events around ``lpvjax.cli.main``.
DRIVER = r"""
import collections, json, sys, time
t0 = time.perf_counter()
import jax
events, seconds = collections.Counter(), collections.Counter()
jax.monitoring.register_event_listener(lambda name, **kw: events.update([name]))
jax.monitoring.register_event_duration_secs_listener(lambda name, d, **kw: seconds.update({name: d}))
from lpvjax import cli
t1 = time.perf_counter()
rc = cli.main(sys.argv[1:])
t2 = time.perf_counter()
print("BENCH_CACHE " + json.dumps({
    "rc": rc, "import_s": t1 - t0, "command_s": t2 - t1,
    "programs": events["/jax/compilation_cache/compile_requests_use_cache"],
    "hits": events["/jax/compilation_cache/cache_hits"],
    "xla_s": seconds["/jax/core/compile/backend_compile_duration"],
    "trace_s": seconds["/jax/core/compile/jaxpr_trace_duration"],
    "lower_s": seconds["/jax/core/compile/jaxpr_to_mlir_module_duration"],
}), file=sys.stderr)
"""


def _run(args: list[str], cache: Path) -> dict:
    env = dict(os.environ, LPVJAX_CACHE_DIR=str(cache))
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-c", DRIVER, *args], env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    line = next((ln for ln in proc.stderr.splitlines() if ln.startswith("BENCH_CACHE ")), None)
    if proc.returncode != 0 or line is None:
        sys.exit(f"lpvjax {' '.join(args)} failed (exit {proc.returncode}):\n{proc.stderr[-2000:]}")
    return {"wall_s": wall, **json.loads(line.split(" ", 1)[1])}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--command", choices=("fit", "validate", "demo"), default="fit")
    ap.add_argument("--campaign", help="campaign folder (default: the demo's synthetic campaign, written to a "
                    "temporary folder)")
    ap.add_argument("--repeats", type=int, default=1, help="pairs of runs, each with its own empty cache")
    ap.add_argument("--refine", action="store_true", help="with --command fit: lpvjax fit --refine")
    args = ap.parse_args(argv)
    if args.repeats < 1:
        ap.error(f"--repeats {args.repeats}: give a whole number >= 1")
    if args.refine and args.command != "fit":
        ap.error("--refine applies to --command fit only")
    if args.campaign is not None and args.command == "demo":
        ap.error("--campaign does not apply to --command demo (the demo writes its own campaign)")
    if args.campaign is not None and not (Path(args.campaign) / "campaign.json").is_file():
        ap.error(f"--campaign {args.campaign}: no campaign.json there; give a campaign folder")
    with tempfile.TemporaryDirectory(prefix="lpvjax-bench-cache-") as tmp:
        tmp = Path(tmp)
        campaign = args.campaign
        if campaign is None and args.command != "demo":
            from lpvjax.synthetic import write_campaign

            campaign = str(write_campaign(tmp / "campaign"))
        model = tmp / "model.json"
        if args.command == "validate":
            _run(["fit", campaign, "-o", str(model)], tmp / "cache-for-the-model")
        command = {"fit": ["fit", campaign, "-o", str(model)] + (["--refine"] if args.refine else []), "validate": ["validate", str(model), campaign],
                   "demo": ["demo", "-o", str(tmp / "demo")]}[args.command]
        print(f"lpvjax {' '.join(command)}   (load average {os.getloadavg()[0]:.2f} at start)")
        head = (f"{'repeat':>6} {'run':>6} {'wall s':>7} {'import s':>8} {'command s':>9} {'programs':>8} "
                f"{'hits':>5} {'XLA s':>6} {'trace s':>7} {'lower s':>7}")
        print(head + "\n" + "-" * len(head))
        for k in range(args.repeats):
            cache = tmp / f"cache{k}"
            walls = []
            for which in ("first", "second"):
                r = _run(command, cache)
                walls.append(r["wall_s"])
                print(f"{k + 1:>6} {which:>6} {r['wall_s']:7.2f} {r['import_s']:8.2f} {r['command_s']:9.2f} "
                      f"{r['programs']:8d} {r['hits']:5d} {r['xla_s']:6.2f} {r['trace_s']:7.2f} {r['lower_s']:7.2f}")
            print(f"{'':>6} first / second wall: {walls[0] / walls[1]:.2f}x")
        print(f"load average {os.getloadavg()[0]:.2f} at end, {os.cpu_count()} cores")
    return 0


if __name__ == "__main__":
    sys.exit(main())
