#!/usr/bin/env python3
"""Side by side: mux-ocp against the CasADi reference (scripts/casadi_reference.py) on the
paper's two-satellite maneuver, whole commands, the reference's three phases
(`solve --no-verify --no-improve`).

    python3 scripts/side_by_side.py [--step 0.5] [--step 0.1] [--rounds 20] [--bin PATH]
                                    [--mode series,interleaved,after,pages,cpu]

Modes (the default is series,interleaved):
  series       each tool run `rounds` times in a row after 2 warm-up runs (what `hyperfine`
               does); ratio of the medians and of the means
  interleaved  the two tools alternating, `rounds` pairs; ratio of the medians
  after        mux-ocp alone, right after: another mux-ocp run, `sleep 0.4` (the machine idle),
               0.4 s of two busy Python processes, a process writing 64 MiB three times (the
               caches filled with other data), a CasADi run; medians. It shows how much of the
               interleaved figure is the state the machine was left in, not the other tool
  pages        what a fresh page of memory costs this process (4 MiB of anonymous memory
               mapped and written one byte per 4 KiB page), back to back and after 0.4 s idle:
               a run faults in about 1,300 pages (the `faults` column)
  cpu          how steady the machine is: one busy loop per core for 4 s, its speed in each
               50 ms window; the slowest and the median window relative to the fastest (on a
               shared host they can differ by more than the two tools' runs do)

Every run is started with posix_spawn (the overhead of `hyperfine -N`: about 0.7 ms for
/bin/true here) with its output to /dev/null; `cpu` is the child's user + system time and
`faults` its minor page faults (wait4). The scenario is scenarios/two_satellites.toml with
`step` replaced. The series, interleaved and after modes need `pip install casadi`. Exit 2 on
bad arguments or a missing prerequisite, 1 if a run fails."""
import argparse
import mmap
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SWEEP = ("import ctypes\nn = 64 << 20\nb = (ctypes.c_char * n)()\n"
         "for k in range(3):\n    ctypes.memset(b, k + 1, n)\n")
BUSY = "import time\nt = time.time()\nwhile time.time() - t < 0.4: pass\n"
# counts loop passes per 50 ms window for 4 s and prints them
WINDOWS = """import time
out, n, t0 = [], 0, time.perf_counter()
cur, end = t0 + 0.05, t0 + 4.0
while True:
    n += 1
    if n % 1024 == 0:
        t = time.perf_counter()
        if t >= cur:
            out.append(n)
            n, cur = 0, cur + 0.05
        if t >= end:
            break
print(" ".join(map(str, out)))
"""


def run(argv):
    """Wall time (ms), CPU time (ms) and minor page faults of one command; exits 1 if it fails."""
    fa = [(os.POSIX_SPAWN_OPEN, 1, os.devnull, os.O_WRONLY, 0),
          (os.POSIX_SPAWN_OPEN, 2, os.devnull, os.O_WRONLY, 0)]
    exe = argv[0] if os.sep in argv[0] else shutil.which(argv[0])
    t = time.perf_counter()
    pid = os.posix_spawn(exe, argv, os.environ, file_actions=fa)
    _, status, ru = os.wait4(pid, 0)
    wall = 1e3 * (time.perf_counter() - t)
    code = os.waitstatus_to_exitcode(status)
    if code != 0:
        sys.exit(f"side_by_side: `{' '.join(argv)}` exited with {code}")
    return wall, 1e3 * (ru.ru_utime + ru.ru_stime), ru.ru_minflt


def busy_pair():
    a = os.posix_spawn(sys.executable, [sys.executable, "-c", BUSY], os.environ)
    b = os.posix_spawn(sys.executable, [sys.executable, "-c", BUSY], os.environ)
    os.waitpid(a, 0)
    os.waitpid(b, 0)


def line(label, runs):
    w = sorted(r[0] for r in runs)
    q = lambda f: w[min(len(w) - 1, int(f * len(w)))]
    cpu = statistics.median(r[1] for r in runs)
    faults = statistics.median(r[2] for r in runs)
    return (f"  {label:<38} median {statistics.median(w):8.2f} ms  mean {statistics.mean(w):8.2f}"
            f"  q25-q75 {q(0.25):7.2f}-{q(0.75):7.2f}  cpu {cpu:7.2f} ms  faults {faults:6.0f}")


def page_cost(mb=4):
    """Microseconds per fresh 4 KiB page: map `mb` MiB, write one byte into each page."""
    n = mb << 20
    m = mmap.mmap(-1, n)
    t = time.perf_counter()
    for i in range(0, n, 4096):
        m[i] = 1
    d = time.perf_counter() - t
    m.close()
    return 1e6 * d / (n // 4096)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--step", type=float, action="append", help="step size h (default 0.5); repeatable")
    ap.add_argument("--rounds", type=int, default=20, help="runs per tool and mode (default 20)")
    ap.add_argument("--bin", default=os.path.join(ROOT, "target", "release", "mux-ocp"),
                    help="the mux-ocp binary (default target/release/mux-ocp)")
    ap.add_argument("--mode", default="series,interleaved",
                    help="comma-separated: series, interleaved, after, pages, cpu (default series,interleaved)")
    a = ap.parse_args()
    modes = [m for m in a.mode.split(",") if m]
    valid = ("series", "interleaved", "after", "pages", "cpu")
    bad = [m for m in modes if m not in valid]
    if bad or not modes:
        ap.error(f"--mode: unknown {bad}; valid: {', '.join(valid)}")
    if a.rounds < 1:
        ap.error("--rounds: at least 1")
    steps = a.step or [0.5]
    if any(not (0 < h <= 117.0) for h in steps):
        ap.error("--step: a step size in (0, 117] seconds")
    per_step = [m for m in modes if m in ("series", "interleaved", "after")]
    if per_step and not os.access(a.bin, os.X_OK):
        print(f"side_by_side: {a.bin} is not an executable (build it: cargo build --release)", file=sys.stderr)
        sys.exit(2)
    if per_step:
        try:
            import casadi  # noqa: F401  (these modes run the reference)
        except ImportError:
            print("side_by_side: the CasADi reference needs `pip install casadi`", file=sys.stderr)
            sys.exit(2)
    base = open(os.path.join(ROOT, "scenarios", "two_satellites.toml")).read()
    tmp = tempfile.mkdtemp(prefix="side_by_side-")
    try:
        for h in steps if per_step else []:
            scen = os.path.join(tmp, f"S{h:g}.toml")
            text, k = re.subn(r"(?m)^step\s*=.*$", f"step = {h!r}", base)
            if k != 1:
                sys.exit("side_by_side: scenarios/two_satellites.toml has no single `step = ` line")
            open(scen, "w").write(text)
            out = os.path.join(tmp, "out")
            mux = [a.bin, "solve", scen, "--no-verify", "--no-improve", "--out-dir", out, "-q"]
            cas = [sys.executable, os.path.join(ROOT, "scripts", "casadi_reference.py"), f"{h!r}"]
            print(f"h = {h:g}: {a.rounds} rounds, load average {os.getloadavg()[0]:.2f}")
            if "series" in modes:
                r = {}
                for name, cmd in (("CasADi", cas), ("mux-ocp", mux)):
                    for _ in range(2):
                        run(cmd)
                    r[name] = [run(cmd) for _ in range(a.rounds)]
                    print(line(f"series, {name}", r[name]))
                med = {k: statistics.median(x[0] for x in v) for k, v in r.items()}
                mean = {k: statistics.mean(x[0] for x in v) for k, v in r.items()}
                print(f"  series ratio: {med['CasADi'] / med['mux-ocp']:.1f}x (medians), "
                      f"{mean['CasADi'] / mean['mux-ocp']:.1f}x (means)")
            if "interleaved" in modes:
                run(cas)
                run(mux)
                r = {"CasADi": [], "mux-ocp": []}
                for _ in range(a.rounds):
                    r["CasADi"].append(run(cas))
                    r["mux-ocp"].append(run(mux))
                for name, v in r.items():
                    print(line(f"interleaved, {name}", v))
                med = {k: statistics.median(x[0] for x in v) for k, v in r.items()}
                print(f"  interleaved ratio: {med['CasADi'] / med['mux-ocp']:.1f}x (medians)")
            if "after" in modes:
                before = {
                    "after mux-ocp": lambda: run(mux),
                    "after sleep 0.4 s": lambda: time.sleep(0.4),
                    "after 2 busy processes 0.4 s": busy_pair,
                    "after a 64 MiB memory sweep": lambda: run([sys.executable, "-c", SWEEP]),
                    "after CasADi": lambda: run(cas),
                }
                r = {k: [] for k in before}
                run(mux)
                for i in range(a.rounds):
                    keys = list(before) if i % 2 == 0 else list(before)[::-1]
                    for k in keys:
                        before[k]()
                        r[k].append(run(mux))
                for k, v in r.items():
                    print(line(f"mux-ocp {k}", v))
        if "cpu" in modes:
            procs = [subprocess.Popen([sys.executable, "-c", WINDOWS], stdout=subprocess.PIPE, text=True)
                     for _ in range(os.cpu_count() or 1)]
            for k, p in enumerate(procs):
                w = [int(x) for x in p.communicate()[0].split()]
                if w:
                    top = max(w)
                    print(f"cpu: busy loop {k + 1}, speed per 50 ms window relative to its fastest: "
                          f"slowest {min(w) / top:.2f}, median {statistics.median(w) / top:.2f} "
                          f"({len(w)} windows)")
        if "pages" in modes:
            warm = [page_cost() for _ in range(a.rounds)]
            idle = []
            for _ in range(a.rounds):
                time.sleep(0.4)
                idle.append(page_cost())
            print(f"fresh pages: {statistics.median(warm):.2f} us each back to back, "
                  f"{statistics.median(idle):.2f} us after 0.4 s idle (medians of {a.rounds})")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
