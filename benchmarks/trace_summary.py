"""Where a device's time goes: a summary of a ``jax.profiler`` Perfetto trace.

    python benchmarks/trace_summary.py TRACE_DIR [--iterations N] [--top 15]

Reads the newest ``perfetto_trace.json.gz`` under ``TRACE_DIR`` (``jax.profiler.trace(dir,
create_perfetto_trace=True)``). Per process of the trace (the host, each device), per thread (a device's
streams): the number of complete events, their summed duration and the span from the first start to the last end;
then the ``--top`` event names by summed duration on the busiest device thread. With ``--iterations`` the counts
and times are also given per iteration. A device whose events sum to far less than their span is launch- or
host-bound: the gaps between kernels are the time.
"""

from __future__ import annotations

import argparse
import collections
import gzip
import json
import pathlib


def load_events(trace_dir: str | pathlib.Path) -> tuple[list[dict], dict, dict]:
    """(complete events, {pid: process name}, {(pid, tid): thread name}) of the newest trace under ``trace_dir``."""
    paths = sorted(pathlib.Path(trace_dir).rglob("perfetto_trace.json.gz"), key=lambda p: p.stat().st_mtime)
    if not paths:
        raise FileNotFoundError(f"no perfetto_trace.json.gz under {trace_dir}")
    with gzip.open(paths[-1], "rt") as f:
        data = json.load(f)
    events = data["traceEvents"] if isinstance(data, dict) else data
    procs, threads, done = {}, {}, []
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            procs[e["pid"]] = e.get("args", {}).get("name", str(e["pid"]))
        elif e.get("ph") == "M" and e.get("name") == "thread_name":
            threads[(e["pid"], e.get("tid"))] = e.get("args", {}).get("name", str(e.get("tid")))
        elif e.get("ph") == "X" and "dur" in e:
            done.append(e)
    return done, procs, threads


def summarise(trace_dir: str | pathlib.Path, iterations: int = 1, top: int = 15) -> str:
    """The summary of the module docstring, as text."""
    events, procs, threads = load_events(trace_dir)
    by_thread = collections.defaultdict(list)
    for e in events:
        by_thread[(e["pid"], e.get("tid"))].append(e)
    lines = [f"{'process / thread':60s} {'events':>9s} {'per it.':>8s} {'busy ms':>10s} {'span ms':>10s} {'busy %':>7s}"]
    busiest, busiest_ms = None, -1.0
    for key in sorted(by_thread, key=lambda k: (procs.get(k[0], ""), str(threads.get(k, "")))):
        evs = by_thread[key]
        busy = sum(e["dur"] for e in evs) / 1e3
        span = (max(e["ts"] + e["dur"] for e in evs) - min(e["ts"] for e in evs)) / 1e3
        name = f"{procs.get(key[0], key[0])} / {threads.get(key, key[1])}"[:60]
        lines.append(f"{name:60s} {len(evs):9d} {len(evs) / iterations:8.0f} {busy:10.2f} {span:10.2f} "
                     f"{100 * busy / max(span, 1e-9):6.1f}%")
        is_device = "host" not in procs.get(key[0], "").lower() and "python" not in procs.get(key[0], "").lower()
        if is_device and busy > busiest_ms:
            busiest, busiest_ms = key, busy
    if busiest is not None:
        totals, counts = collections.Counter(), collections.Counter()
        for e in by_thread[busiest]:
            totals[e["name"]] += e["dur"] / 1e3
            counts[e["name"]] += 1
        lines.append(f"\ntop events of {procs.get(busiest[0])} / {threads.get(busiest, busiest[1])} "
                     f"(ms in all, count, mean us):")
        for name, ms in totals.most_common(top):
            lines.append(f"  {ms:10.2f} {counts[name]:8d} {1e3 * ms / counts[name]:9.1f}  {name[:90]}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("trace_dir")
    ap.add_argument("--iterations", type=int, default=1, help="iterations the trace holds (per-iteration counts)")
    ap.add_argument("--top", type=int, default=15)
    args = ap.parse_args()
    print(summarise(args.trace_dir, args.iterations, args.top))


if __name__ == "__main__":
    main()
