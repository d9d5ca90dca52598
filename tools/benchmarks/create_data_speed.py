"""Benchmark: `ddeval create-data` wall time, CPU time and peak memory at mini and trainval scale.

    python tools/benchmarks/create_data_speed.py --mini /tmp/syn_mini --trainval /tmp/syn_trainval [--workers 2]
        [--repeat 3]

Each run is the real command in a fresh process (``python -m ddeval --quiet create-data ... --out <temp dir>``), so
interpreter start and imports count. Printed per run: wall seconds, user + system CPU seconds of the whole process
tree, the command's own split (table load / scenes / writing), the largest resident set of one process (``ru_maxrss``)
and the peak of the process tree's summed proportional set size (PSS: pages shared by the forked workers counted
once), sampled every second from ``/proc``; plus the 1-minute load average before the run (other jobs on the machine
slow every number down). Outputs go to a temporary folder that is removed afterwards (``--keep DIR``: to
``DIR/<scale>``, kept, e.g. to compare them with another version's).
"""
from __future__ import annotations

import argparse
import os
import re
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Dict, List, Optional

VERSIONS = {"mini": "v1.0-mini", "trainval": "v1.0-trainval"}
SUMMARY = re.compile(r"in ([\d.]+) s with \d+ worker\(s\) \(load ([\d.]+) s, convert ([\d.]+) s, write ([\d.]+) s\)")


def tree_pids(root: int) -> List[int]:
    """``root`` and all its descendants (from ``/proc/<pid>/task/<tid>/children``)."""
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        try:
            for task in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{task}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except OSError:
            continue
    return out


def pss_kb(pid: int) -> int:
    """Proportional set size of one process in kB (0 if it is gone)."""
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


class PeakSampler(threading.Thread):
    """Samples the summed PSS of a process tree until :meth:`stop`; ``peak_kb`` is the largest sum seen."""

    def __init__(self, pid: int, interval_s: float = 1.0):
        super().__init__(daemon=True)
        self.pid, self.interval_s, self.peak_kb = pid, interval_s, 0
        self._done = threading.Event()

    def run(self) -> None:
        while not self._done.is_set():
            self.peak_kb = max(self.peak_kb, sum(pss_kb(p) for p in tree_pids(self.pid)))
            self._done.wait(self.interval_s)

    def stop(self) -> None:
        self._done.set()
        self.join()


def run_once(dataroot: str, version: str, workers: int, keep: Optional[str] = None) -> Dict[str, Optional[float]]:
    """One ``create-data`` run into a temporary folder (or into ``keep``, left in place); its timings and memory."""
    out = tempfile.mkdtemp(prefix="cd_bench_")
    cmd = [sys.executable, "-m", "ddeval", "--quiet", "create-data", "--dataroot", dataroot, "--version", version,
           "--out", keep or os.path.join(out, "infos"), "--workers", str(workers), "--overwrite"]
    load = os.getloadavg()[0]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sampler = PeakSampler(proc.pid)
    sampler.start()
    stdout, stderr = proc.communicate()
    wall = time.perf_counter() - t0
    sampler.stop()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    shutil.rmtree(out, ignore_errors=True)
    if proc.returncode != 0:
        raise SystemExit(f"create-data failed ({proc.returncode}):\n{stderr[-2000:]}")
    m = SUMMARY.search(stdout)
    return {"wall_s": wall, "cpu_s": (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime),
            "load_s": float(m.group(2)) if m else None, "convert_s": float(m.group(3)) if m else None,
            "write_s": float(m.group(4)) if m else None, "max_rss_mb": after.ru_maxrss / 1024,
            "peak_pss_mb": sampler.peak_kb / 1024, "loadavg": load}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--mini", help="a v1.0-mini dataroot (e.g. make-synthetic --preset mini)")
    p.add_argument("--trainval", help="a v1.0-trainval dataroot (e.g. make-synthetic --preset trainval --no-images)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--repeat", type=int, default=1, help="runs per dataroot")
    p.add_argument("--keep", help="write the outputs of each scale to KEEP/<scale> and leave them there")
    args = p.parse_args()
    roots = {k: getattr(args, k) for k in VERSIONS if getattr(args, k)}
    if not roots:
        p.error("give --mini and/or --trainval")
    print(f"{'scale':<9}{'run':>4}{'wall s':>9}{'cpu s':>8}{'load s':>8}{'scenes s':>10}{'write s':>9}"
          f"{'max RSS MB':>12}{'peak PSS MB':>13}{'loadavg':>9}")
    for scale, root in roots.items():
        if not Path(root, VERSIONS[scale]).is_dir():
            raise SystemExit(f"{root} has no {VERSIONS[scale]}/ folder")
        for i in range(args.repeat):
            r = run_once(root, VERSIONS[scale], args.workers, args.keep and os.path.join(args.keep, scale))
            cols = [f"{r[k]:.2f}" if r[k] is not None else "?" for k in ("load_s", "convert_s", "write_s")]
            print(f"{scale:<9}{i + 1:>4}{r['wall_s']:>9.2f}{r['cpu_s']:>8.2f}{cols[0]:>8}{cols[1]:>10}{cols[2]:>9}"
                  f"{r['max_rss_mb']:>12.0f}{r['peak_pss_mb']:>13.0f}{r['loadavg']:>9.2f}", flush=True)


if __name__ == "__main__":
    main()
