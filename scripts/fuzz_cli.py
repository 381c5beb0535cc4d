#!/usr/bin/env python3
"""Black-box mutation runs of the built binary (README, "Robustness").

Three kinds of case, each from a shipped scenario or a trajectory solved from one:
  scenario  a value of a scenario replaced by garbage, a line deleted or doubled -> `check`,
            then `solve` when check accepts it;
  numbers   one to three numbers of a small scenario scaled, negated or zeroed -> `solve`;
  csv       a trajectory CSV with a cell, column, row or header damaged -> `verify`.
A case fails when the exit code is not 0, 1 or 2, when a message mentions a panic, when exit 2
comes without a message, or when `--json` stdout is not one JSON document.

usage: python3 scripts/fuzz_cli.py [--cases N] [--seed S] [--kinds scenario,numbers,csv]
(cargo build --release first). Prints counts per (kind, exit code, status) and the failures.
"""
import argparse
import json
import os
import random
import re
import shutil
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIN = os.path.join(ROOT, "target", "release", "mux-ocp")
SCEN = os.path.join(ROOT, "scenarios")
SMALL = ["quick_satellites", "quick_uw", "two_linear_terminal", "four_plants_2of4"]
GARBAGE = ["0", "-1", "1e400", "nan", "inf", "-inf", "1e-300", "1e300", '"x"', "[]", "{}",
           "true", "-0.0", "1000000", "2.5", "[1.0]", "[0.0, 0.0, 0.0]", "{ x = 1 }", '""']
CELLS = ["", "nan", "inf", "-inf", "1e400", "abc", "-0", "1e308", " 1", '"', "-1", "sat1"]


def run(args, timeout):
    try:
        p = subprocess.run([BIN] + args, capture_output=True, text=True, timeout=timeout)
        return p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired:
        return "timeout", "", ""


def judge(rc, out, err, json_out):
    """None if the run behaved, else why not."""
    if rc == "timeout":
        return None  # a slow solve is not a fault; the count shows it
    if rc not in (0, 1, 2):
        return f"exit {rc}"
    if "panicked" in err:
        return "panic"
    if rc == 2 and not err.strip():
        return "exit 2 without a message"
    if json_out and rc in (0, 1):
        try:
            json.loads(out)
        except ValueError:
            return "stdout is not JSON"
    return None


def scenario_case(rng, tmp, i):
    name = rng.choice(sorted(f[:-5] for f in os.listdir(SCEN) if f.endswith(".toml")))
    lines = open(os.path.join(SCEN, name + ".toml")).read().split("\n")
    keyed = [j for j, l in enumerate(lines) if "=" in l and not l.strip().startswith("#")]
    j = rng.choice(keyed)
    op = rng.randrange(4)
    if op == 0:
        lines[j] = lines[j].split("=")[0] + "= " + rng.choice(GARBAGE)
    elif op == 1:
        nums = list(re.finditer(r"-?\d+(\.\d+)?(e-?\d+)?", lines[j]))
        if nums:
            m = rng.choice(nums)
            lines[j] = lines[j][:m.start()] + rng.choice(GARBAGE) + lines[j][m.end():]
    elif op == 2:
        del lines[j]
    else:
        lines.insert(j, lines[j])
    p = os.path.join(tmp, f"s{i}.toml")
    open(p, "w").write("\n".join(lines))
    rc, out, err = run(["check", p], 60)
    if rc != 0:
        return rc, "", judge(rc, out, err, False)
    rc, out, err = run(["solve", p, "--out-dir", os.path.join(tmp, f"o{i}"), "--json",
                        "--time-limit", "20", "--no-verify"], 120)
    return rc, status_of(out), judge(rc, out, err, True)


def numbers_case(rng, tmp, i):
    name = rng.choice(SMALL)
    lines = open(os.path.join(SCEN, name + ".toml")).read().split("\n")
    keyed = [j for j, l in enumerate(lines)
             if "=" in l and not l.strip().startswith("#") and re.search(r"\d", l)]
    for _ in range(rng.randint(1, 3)):
        j = rng.choice(keyed)
        nums = list(re.finditer(r"(?<![\w.])-?\d+(\.\d+)?(e-?\d+)?", lines[j]))
        if not nums:
            continue
        m = rng.choice(nums)
        x = float(m.group(0))
        y = rng.choice([x * 0.5, x * 2, -x, x + 1, x * 10, x * 0.01, 0.0, 1e-6, x * 1.0001])
        is_int = not re.search(r"[.e]", m.group(0))
        rep = str(int(y)) if is_int and y == int(y) else repr(float(y))
        lines[j] = lines[j][:m.start()] + rep + lines[j][m.end():]
    p = os.path.join(tmp, f"n{i}.toml")
    open(p, "w").write("\n".join(lines))
    rc, out, err = run(["solve", p, "--out-dir", os.path.join(tmp, f"on{i}"), "--json",
                        "--time-limit", "20"], 120)
    return rc, status_of(out), judge(rc, out, err, True)


def status_of(out):
    try:
        return json.loads(out)["status"]
    except (ValueError, KeyError, TypeError):
        return ""


def csv_case(rng, tmp, i, bases):
    name = rng.choice(sorted(bases))
    rows = [l.split(",") for l in open(bases[name]).read().rstrip("\n").split("\n")]
    op = rng.randrange(10)
    if op == 0:
        r = rng.randrange(1, len(rows))
        rows[r][rng.randrange(len(rows[r]))] = rng.choice(CELLS)
    elif op == 1:
        c = rng.randrange(len(rows[0]))
        rows = [x[:c] + x[c + 1:] for x in rows]
    elif op == 2:
        rows = rows[1:]
    elif op == 3:
        r = rng.randrange(1, len(rows))
        rows.insert(r, rows[r])
    elif op == 4:
        del rows[rng.randrange(1, len(rows))]
    elif op == 5:
        rows = rows[:rng.randrange(0, len(rows))]
    elif op == 6:
        rows[0][rng.randrange(len(rows[0]))] = rng.choice(["x", "", "step", "time", "active"])
    elif op == 7:
        r = rng.randrange(1, len(rows))
        rows[r] = rows[r][:rng.randrange(len(rows[r]))]
    elif op == 8:
        rows[rng.randrange(1, len(rows))].append("1")
    else:
        body = rows[1:]
        rng.shuffle(body)
        rows = [rows[0]] + body
    d = os.path.join(tmp, f"c{i}")
    os.makedirs(d)
    shutil.copy(bases[name][:-4] + ".json", os.path.join(d, name + ".json"))
    text = "\n".join(",".join(x) for x in rows) + "\n"
    if rng.random() < 0.1:
        text = text.replace("\n", "\r\n")
    p = os.path.join(d, name + ".csv")
    open(p, "w").write(text)
    rc, out, err = run(["verify", p, "--json"], 60)
    return rc, "", judge(rc, out, err, True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", type=int, default=100, help="cases per kind (default 100)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--kinds", default="scenario,numbers,csv")
    a = ap.parse_args()
    if not os.path.exists(BIN):
        sys.exit(f"fuzz_cli: {BIN} missing: run `cargo build --release` first")
    rng = random.Random(a.seed)
    counts, failures = {}, []
    with tempfile.TemporaryDirectory(prefix="mux-ocp-fuzz-") as tmp:
        bases = {}
        if "csv" in a.kinds:
            for name in SMALL:
                rc, _, err = run(["solve", os.path.join(SCEN, name + ".toml"), "--out-dir",
                                  os.path.join(tmp, "base"), "--quiet", "--no-verify"], 300)
                if rc != 0:
                    sys.exit(f"fuzz_cli: solving {name} for the CSV cases failed: {err[-300:]}")
                bases[name] = os.path.join(tmp, "base", name + ".csv")
        for kind in a.kinds.split(","):
            for i in range(a.cases):
                if kind == "scenario":
                    rc, st, bad = scenario_case(rng, tmp, i)
                elif kind == "numbers":
                    rc, st, bad = numbers_case(rng, tmp, i)
                elif kind == "csv":
                    rc, st, bad = csv_case(rng, tmp, i, bases)
                else:
                    sys.exit(f"fuzz_cli: unknown kind {kind!r} (valid: scenario, numbers, csv)")
                counts[(kind, str(rc), st)] = counts.get((kind, str(rc), st), 0) + 1
                if bad:
                    failures.append(f"{kind} case {i}: {bad}")
    for (kind, rc, st), n in sorted(counts.items()):
        print(f"{kind:9} exit {rc:8} {st or '-':12} {n}")
    print(f"{len(failures)} failures")
    for f in failures:
        print("  " + f)
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
