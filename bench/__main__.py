"""``python -m bench`` (``make bench``): run every benchmark module's ``run() -> dict`` and print the medians.

The modules are an explicit list (no discovery by file pattern at run time): add a new
``bench/<name>_bench.py`` here. A listed module that is not present is skipped with a message; one
that fails is reported and makes the exit code 1. Timings are printed, never asserted.

Options: ``--only NAME`` (repeatable) runs just those modules; ``--json`` prints the raw results.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
import traceback

MODULES = (
    "core_bench",    # rigcore: closed loop, region of attraction, rig sim
    "logger_bench",  # logger service and MCAP I/O
    "rig_bench",     # the rig: lockstep wall time, realtime latency, loop lateness
    "designer_bench",  # path designer: simulate round trip, edit-to-redraw in the browser
    "report_bench",    # scenario report of a one-hour recording
    "viz_bench",       # viz memory under the rig's traffic in real time (VIZ_BENCH_S, default 60 s)
    "multihost_bench",  # a lockstep run across three network namespaces against loopback
)


def _fmt_s(x) -> str:
    if x is None:
        return "-"
    if x < 1e-3:
        return f"{x * 1e6:.1f} us"
    if x < 1.0:
        return f"{x * 1e3:.2f} ms"
    return f"{x:.3f} s"


def _print_results(module: str, results: dict) -> None:
    print(f"== bench.{module}")
    timed = {k: v for k, v in results.items() if isinstance(v, dict) and "median_s" in v}
    other = {k: v for k, v in results.items() if k not in timed}
    if timed:
        w = max(len(k) for k in timed)
        print(f"  {'benchmark':<{w}}  {'median':>10}  {'target':>10}  {'ratio':>6}  repeats")
        for name, r in timed.items():
            ratio = r.get("ratio")
            if ratio is None and r.get("target_s"):
                ratio = r["median_s"] / r["target_s"]
            ratio_s = "-" if ratio is None else f"{ratio:.2f}"
            print(f"  {name:<{w}}  {_fmt_s(r['median_s']):>10}  {_fmt_s(r.get('target_s')):>10}  {ratio_s:>6}  "
                  f"{r.get('repeats', '-')}")
            if r.get("what"):
                print(f"  {'':<{w}}    {r['what']}")
    for name, value in other.items():
        print(f"  {name}: {json.dumps(value, default=str)}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__.splitlines()[0])
    ap.add_argument("--only", action="append", choices=MODULES, help="run only this module (repeatable)")
    ap.add_argument("--json", action="store_true", help="print all results as one JSON object")
    args = ap.parse_args(argv)
    failed = []
    everything = {}
    for name in args.only or MODULES:
        sys.stdout.flush()
        qual = f"{__package__ or 'bench'}.{name}"
        try:
            mod = importlib.import_module(qual)
        except ModuleNotFoundError as exc:
            if exc.name == qual:
                print(f"== bench.{name}: not present (bench/{name}.py missing), skipped")
                continue
            failed.append(name)
            print(f"== bench.{name}: import failed: {exc}", file=sys.stderr)
            continue
        except Exception:  # noqa: BLE001 - one broken module must not hide the others
            failed.append(name)
            print(f"== bench.{name}: import failed:\n{traceback.format_exc()}", file=sys.stderr)
            continue
        run = getattr(mod, "run", None)
        if not callable(run):
            failed.append(name)
            print(f"== bench.{name}: has no run() -> dict", file=sys.stderr)
            continue
        try:
            results = run()
        except Exception:  # noqa: BLE001
            failed.append(name)
            print(f"== bench.{name}: run() failed:\n{traceback.format_exc()}", file=sys.stderr)
            continue
        everything[name] = results
        if not args.json:
            _print_results(name, results)
            sys.stdout.flush()
    if args.json:
        print(json.dumps(everything, indent=2, default=str))
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
