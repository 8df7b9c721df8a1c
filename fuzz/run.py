"""Run every atheris harness for a fixed number of inputs; write what was tried and what broke.

    python -m fuzz.run [--runs 20000] [--only mavlink can zenoh_cmd] [--seed 1] [--fresh] [--out out/fuzz]

Each harness (fuzz/fuzz_<name>.py) runs in its own process with libFuzzer's
``-runs=N`` and a fixed ``-seed``, on a corpus kept in OUT/corpus/<name> (seeded
by the harness when empty; ``--fresh`` starts it again), so later runs go on
from the coverage earlier ones reached.  Crashes are the harness's
``FUZZ-CRASH`` lines (an exception or a broken invariant, input saved in
OUT/crashes/) and any abnormal end (a native crash, a timeout or running out
of memory, which libFuzzer reports and saves itself).  Prints a table and
writes OUT/fuzz.json; exit status 1 if anything crashed.

Needs atheris: ``pip install -e '.[fuzz]'``.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
HARNESSES = ("mavlink", "can", "zenoh_cmd")


def run_one(name: str, runs: int, seed: int, out: Path, timeout_s: float) -> dict:
    corpus = out / "corpus" / name
    crashes = out / "crashes"
    corpus.mkdir(parents=True, exist_ok=True)
    crashes.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", f"fuzz.fuzz_{name}", f"-runs={runs}", f"-seed={seed}", "-timeout=10",
           "-rss_limit_mb=3072", "-print_final_stats=1", f"-artifact_prefix={crashes}/{name}-", str(corpus)]
    t0 = time.monotonic()
    try:
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, timeout=timeout_s,
                           env={**os.environ, "FUZZ_OUT": str(out)})
        rc, err = p.returncode, p.stderr.decode("utf-8", "replace")
    except subprocess.TimeoutExpired as e:
        rc, err = None, (e.stderr or b"").decode("utf-8", "replace")
    wall = time.monotonic() - t0
    (out / f"{name}.log").write_text(err)
    found = []
    for line in err.splitlines():
        if line.startswith("FUZZ-CRASH "):
            _, sig, rest = line[len("FUZZ-CRASH "):].split(" | ", 2)      # name | signature | detail | input
            detail, path = rest.rsplit(" | ", 1)
            found.append({"signature": sig, "detail": detail, "input": path})
    m = re.search(r"stat::number_of_executed_units:\s*(\d+)", err) or re.search(r"Done (\d+) runs", err)
    executed = int(m.group(1)) if m else None
    cov = re.findall(r"cov: (\d+)", err)
    abnormal = rc != 0
    if abnormal:
        art = re.findall(r"Test unit written to (\S+)", err)
        why = next((x for x in ("deadly signal", "timeout", "out-of-memory", "Python exception")
                    if x in err), "exit code " + str(rc) if rc is not None else f"no end within {timeout_s:g} s")
        found.append({"signature": f"abnormal end: {why}", "detail": err.strip().splitlines()[-1] if err.strip()
                      else "", "input": art[-1] if art else None})
    return {"inputs": executed, "inputs_requested": runs, "seconds": round(wall, 2),
            "coverage_edges": int(cov[-1]) if cov else None, "corpus_files": sum(1 for _ in corpus.iterdir()),
            "exit_code": rc, "crashes": found, "log": str(out / f"{name}.log")}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=20000, help="inputs per harness (libFuzzer -runs)")
    ap.add_argument("--only", nargs="+", choices=HARNESSES, default=list(HARNESSES))
    ap.add_argument("--seed", type=int, default=1, help="libFuzzer -seed, for a repeatable run")
    ap.add_argument("--fresh", action="store_true", help="start from the harnesses' seeds, not the kept corpus")
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "fuzz")
    ap.add_argument("--timeout-s", type=float, default=900.0, help="per harness, wall clock")
    a = ap.parse_args(argv)
    try:
        import atheris  # noqa: F401
    except ImportError:
        print("fuzz.run: atheris is not installed (pip install -e '.[fuzz]')", file=sys.stderr)
        return 2
    a.out.mkdir(parents=True, exist_ok=True)
    if a.fresh:
        for n in a.only:
            shutil.rmtree(a.out / "corpus" / n, ignore_errors=True)
    from importlib.metadata import version
    doc = {"date": dt.datetime.now().isoformat(timespec="seconds"), "python": platform.python_version(),
           "platform": platform.platform(), "atheris": version("atheris"), "seed": a.seed, "harnesses": {}}
    for n in a.only:
        r = run_one(n, a.runs, a.seed, a.out, a.timeout_s)
        doc["harnesses"][n] = r
        print(f"{n:10s} {r['inputs'] if r['inputs'] is not None else '?':>8} inputs in {r['seconds']:7.1f} s  "
              f"coverage {r['coverage_edges']}  crashes {len(r['crashes'])}", flush=True)
        for c in r["crashes"]:
            print(f"    {c['signature']}: {c['detail'][:120]} ({c['input']})")
    doc["total_inputs"] = sum(r["inputs"] or 0 for r in doc["harnesses"].values())
    doc["total_crashes"] = sum(len(r["crashes"]) for r in doc["harnesses"].values())
    (a.out / "fuzz.json").write_text(json.dumps(doc, indent=2) + "\n")
    print(f"{doc['total_inputs']} inputs, {doc['total_crashes']} crashes: {a.out / 'fuzz.json'}")
    return 1 if doc["total_crashes"] else 0


if __name__ == "__main__":
    sys.exit(main())
