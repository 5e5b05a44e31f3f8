#!/usr/bin/env python3
"""Speed / memory benchmark of ``lpvjax.subspace.identify`` against SLICOT and nfoursid.

Problem: ``../shared/bench/subspace_problem.py`` (battery-like, LTI in the scheduling input
``mu``: m = 20 inputs from 9 spline knots, l = 1 output, true order n = 2, eigenvalues 0.9 and
0.99), block rows i = 10, for N = 1e4, 1e5, 1e6 by default.

Every (tool, N) runs in its own subprocess so that peak-memory numbers do not mix:

* ``compile`` = first call minus the warm median (lpvjax: XLA compilation; others ~0),
* ``warm`` = median of ``--repeats`` calls after the first, same process,
* ``peak MB`` = peak RSS over the whole run (first call included, hence compilation for
  lpvjax) minus the RSS right after the data were loaded (tool imported and, for JAX, the
  backend initialised first); ``warm MB`` = peak RSS during the warm calls minus the RSS just
  before them (the working memory of one call; ``/proc/self/clear_refs`` resets the
  high-water mark),
* ``eig err`` = max |sorted eigenvalues of A - truth|.

Tools: lpvjax (``method="n4sid"`` and ``"moesp"``, order by largest singular-value gap; ``-1t``:
XLA CPU on one thread via ``XLA_FLAGS``),
SLICOT through the PyPI package ``ctrlsys`` (IB01AD ``ALG='C'`` Cholesky, ``BATCH='O'``, order
from IB01AD's gap rule ``TOL=-1``, then IB01BD ``JOB='A'``; METH 'N' and 'M'; each with the
default OpenBLAS threads and with ``OPENBLAS_NUM_THREADS=1`` (``-1t``), because on a small
shared machine the threaded OpenBLAS is several times slower), and ``nfoursid``
(PO-MOESP with an explicit Hankel and numpy QR; skipped above ``--nfoursid-max`` samples unless
``--force-nfoursid``).  A tool that is not importable is reported as skipped.

Usage::

    python benchmarks/bench_subspace_speed.py                  # N = 1e4 1e5 1e6
    python benchmarks/bench_subspace_speed.py --n 10000 100000 --repeats 5
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

PROBLEM = Path(__file__).resolve().parents[1].parent / "shared" / "bench" / "subspace_problem.py"
TOOLS = ["lpvjax-n4sid", "lpvjax-n4sid-1t", "lpvjax-moesp", "slicot-N", "slicot-N-1t", "slicot-M",
         "slicot-M-1t", "nfoursid"]
#: single-threaded XLA CPU (for a like-for-like comparison with single-threaded OpenBLAS)
XLA_1T = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


# ---------------------------------------------------------------------------------------------
# memory helpers (Linux /proc)
# ---------------------------------------------------------------------------------------------


def _status_kb(key: str) -> float:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith(key + ":"):
                    return float(line.split()[1])
    except OSError:
        pass
    import resource

    return float(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def _reset_peak() -> bool:
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


# ---------------------------------------------------------------------------------------------
# child: one tool, one N
# ---------------------------------------------------------------------------------------------


def _runner(tool: str, block_rows: int):
    """Import the tool (before loading data) and return ``f(u, y) -> A``."""
    if tool.startswith("lpvjax"):
        import jax.numpy as jnp

        import lpvjax  # noqa: F401
        from lpvjax.subspace import identify

        jnp.zeros(1).block_until_ready()  # initialise the backend before the data are loaded

        method = tool.split("-")[1]

        def run(u, y):
            return np.asarray(identify(u, y, block_rows=block_rows, method=method).A)

        return run
    if tool.startswith("slicot"):
        import ctrlsys

        meth = tool.split("-")[1]

        def run(u, y):
            uf = u if u.flags.f_contiguous else np.asfortranarray(u)
            yf = y if y.flags.f_contiguous else np.asfortranarray(y)
            n, r, sv, iwarn, info = ctrlsys.ib01ad(
                meth, "C", "M" if meth == "M" else "N", "O", "N", "N", block_rows,
                u.shape[1], y.shape[1], uf, yf, 0.0, -1.0)
            if info != 0:
                raise RuntimeError(f"IB01AD info={info}")
            out = ctrlsys.ib01bd(meth, "A", "N", block_rows, int(n), u.shape[1], y.shape[1],
                                 u.shape[0], r, 0.0)
            if out[-1] != 0:
                raise RuntimeError(f"IB01BD info={out[-1]}")
            return np.asarray(out[0])

        return run
    if tool == "nfoursid":
        import pandas as pd
        from nfoursid.nfoursid import NFourSID

        def run(u, y):
            cols_u = [f"u{k}" for k in range(u.shape[1])]
            cols_y = [f"y{k}" for k in range(y.shape[1])]
            df = pd.DataFrame(np.hstack([u, y]), columns=cols_u + cols_y)
            nf = NFourSID(df, output_columns=cols_y, input_columns=cols_u,
                          num_block_rows=block_rows)
            nf.subspace_identification()
            ss, _ = nf.system_identification(rank=2)
            return np.asarray(ss.a)

        return run
    raise ValueError(tool)


def child(args) -> int:
    out = {"tool": args.child}
    try:
        run = _runner(args.child, args.block_rows)
    except ImportError as exc:
        out["skip"] = f"not importable ({exc.__class__.__name__}: {exc})"
        print("RESULT " + json.dumps(out))
        return 0
    data = np.load(args.data)
    u = np.ascontiguousarray(data["mu"])
    y = np.ascontiguousarray(data["y"].reshape(len(u), -1))
    lam = np.sort(data["lam_true"])
    if args.child.startswith("slicot"):  # SLICOT wants Fortran order; convert before timing
        u, y = np.asfortranarray(u), np.asfortranarray(y)
    rss0 = _status_kb("VmRSS")
    resettable = _reset_peak()
    try:
        t0 = time.perf_counter()
        a = run(u, y)
        t_first = time.perf_counter() - t0
        peak_first = _status_kb("VmHWM") - rss0
        rss1 = _status_kb("VmRSS")
        _reset_peak()
        times = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            a = run(u, y)
            times.append(time.perf_counter() - t0)
        hwm = _status_kb("VmHWM")
        peak_all = max(peak_first, hwm - rss0)
        peak_warm = hwm - rss1
    except MemoryError:
        out["error"] = "MemoryError"
        print("RESULT " + json.dumps(out))
        return 0
    except Exception as exc:  # noqa: BLE001  (report, do not crash the table)
        out["error"] = f"{exc.__class__.__name__}: {str(exc)[:120]}"
        print("RESULT " + json.dumps(out))
        return 0
    ev = np.sort(np.linalg.eigvals(a).real)
    err = float(np.max(np.abs(ev - lam))) if ev.size == lam.size else float("nan")
    warm = float(np.median(times))
    out.update(first=t_first, warm=warm, compile=max(t_first - warm, 0.0),
               peak_mb=peak_all / 1024.0, warm_mb=peak_warm / 1024.0,
               rss_after_first_mb=(rss1 - rss0) / 1024.0, order=int(a.shape[0]), eig_err=err,
               hwm_reset=resettable, times=times)
    print("RESULT " + json.dumps(out))
    return 0


# ---------------------------------------------------------------------------------------------
# parent
# ---------------------------------------------------------------------------------------------


def _load_make(path: Path):
    spec = importlib.util.spec_from_file_location("subspace_problem", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.make


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=float, nargs="+", default=[1e4, 1e5, 1e6],
                    help="sample counts (default: 1e4 1e5 1e6)")
    ap.add_argument("--repeats", type=int, default=3, help="warm calls per tool (median)")
    ap.add_argument("--block-rows", type=int, default=10)
    ap.add_argument("--tools", nargs="+", default=TOOLS, choices=TOOLS)
    ap.add_argument("--nfoursid-max", type=float, default=2e4,
                    help="skip nfoursid above this N (it builds j x j-sized temporaries)")
    ap.add_argument("--force-nfoursid", action="store_true", help="run nfoursid at every N")
    ap.add_argument("--timeout", type=float, default=900.0, help="seconds per subprocess")
    ap.add_argument("--problem", type=Path, default=PROBLEM)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows here")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--data", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        return child(args)
    if not args.problem.exists():
        print(f"problem generator {args.problem} not found", file=sys.stderr)
        return 2
    make = _load_make(args.problem)
    ns = [int(n) for n in args.n]
    print(f"# host: {os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at start; "
          f"python {sys.version.split()[0]}")
    from importlib import metadata

    for dist in ("jax", "ctrlsys", "nfoursid"):
        try:
            ver = metadata.version(dist)
        except metadata.PackageNotFoundError:
            ver = "not installed (its rows are skipped)"
        print(f"# {dist} {ver}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in ns:
            data, meta = make(n)
            path = Path(tmp) / f"problem_{n}.npz"
            np.savez(path, mu=data["mu"], y=data["y"], lam_true=data["lam_true"])
            del data
            for tool in args.tools:
                row = {"N": n, "tool": tool}
                if tool == "nfoursid" and n > args.nfoursid_max and not args.force_nfoursid:
                    row["skip"] = f"N > {args.nfoursid_max:.0e} (use --force-nfoursid)"
                    rows.append(row)
                    continue
                cmd = [sys.executable, __file__, "--child", tool, "--data", str(path),
                       "--repeats", str(args.repeats), "--block-rows", str(args.block_rows)]
                env = dict(os.environ)
                if tool.endswith("-1t"):
                    env["OPENBLAS_NUM_THREADS"] = "1"
                    if tool.startswith("lpvjax"):
                        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + XLA_1T).strip()
                try:
                    proc = subprocess.run(cmd, capture_output=True, text=True, env=env,
                                          timeout=args.timeout)
                    res = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
                    if res:
                        row.update(json.loads(res[-1][7:]))
                    else:
                        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:]
                        row["error"] = f"exit {proc.returncode}: {' '.join(tail)[:120]}"
                except subprocess.TimeoutExpired:
                    row["error"] = f"timed out after {args.timeout:.0f} s"
                rows.append(row)
                print(f"#   done N={n} {tool}: "
                      + (row.get("skip") or row.get("error") or f"warm {row['warm']:.4f} s"),
                      flush=True)
    print(f"# load average {os.getloadavg()[0]:.2f} at end")
    _print_table(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


def _print_table(rows) -> None:
    ref: dict = {}
    for r in rows:
        if r["tool"].startswith("slicot") and "warm" in r:
            key = (r["N"], r["tool"].split("-")[1])
            ref[key] = min(ref.get(key, np.inf), r["warm"])
    hdr = (f"{'N':>8} {'tool':<15} {'first-warm s':>12} {'warm s':>8} {'peak MB':>8} "
           f"{'warm MB':>8} {'n':>2} {'eig err':>9} {'vs SLICOT':>9}")
    print()
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        if "warm" not in r:
            why = r.get("skip") or r.get("error")
            print(f"{r['N']:>8} {r['tool']:<15} {'-- ' + str(why)}")
            continue
        meth = {"n4sid": "N", "moesp": "M"}.get((r["tool"].split("-") + [""])[1])
        ratio = ""
        if r["tool"].startswith("lpvjax") and (r["N"], meth) in ref:
            ratio = f"{r['warm'] / ref[(r['N'], meth)]:.2f}x"
        print(f"{r['N']:>8} {r['tool']:<15} {r['compile']:>12.3f} {r['warm']:>8.4f} "
              f"{r['peak_mb']:>8.1f} {r['warm_mb']:>8.1f} {r['order']:>2} "
              f"{r['eig_err']:>9.2e} {ratio:>9}")
    print()
    print("warm = median of the warm calls (same process); first-warm = first call minus warm "
          "(lpvjax: XLA compilation); peak MB = peak RSS of the whole run minus RSS after "
          "loading the data; warm MB = peak RSS during the warm calls minus RSS before them; "
          "vs SLICOT = lpvjax warm / best SLICOT warm of the same METH letter in this run "
          "(n4sid vs 'N', moesp vs 'M').")


if __name__ == "__main__":
    sys.exit(main())
