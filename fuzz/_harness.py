"""What the three atheris harnesses share: paths, seeds, and recording what breaks.

A harness's target raises (an exception out of the entry point, or an
AssertionError from an invariant it checks) on a bug.  ``run`` catches it,
saves the input under out/fuzz/crashes/, prints one ``FUZZ-CRASH`` line
per new signature (exception type and the innermost project frame) and
goes on, so one run of N inputs reports every distinct crash it met
(fuzz.run collects the lines).  A native crash (a signal) ends the
process; libFuzzer saves that input itself (-artifact_prefix).
"""
from __future__ import annotations

import hashlib
import logging
import os
import sys
import traceback
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
OUT = Path(os.environ.get("FUZZ_OUT", ROOT / "out" / "fuzz"))        # fuzz.run --out sets it
os.environ.setdefault("MAVLINK20", "1")
logging.disable(logging.CRITICAL)      # bad input is logged once per kind: noise at thousands of inputs a second


class Recorder:
    def __init__(self, name: str):
        self.name = name
        self.crash_dir = OUT / "crashes"
        self.seen: set[str] = set()

    def signature(self, e: BaseException) -> str:
        tb = traceback.extract_tb(e.__traceback__)
        ours = [f for f in tb if f.filename.startswith(str(ROOT)) and "/.venv/" not in f.filename]
        code = [f for f in ours if "/fuzz/" not in f.filename]      # the project's code, else the harness's
        f = (code or ours or tb)[-1]
        name = Path(f.filename)
        where = f"{name.relative_to(ROOT) if name.is_relative_to(ROOT) else name}:{f.lineno}"
        return f"{type(e).__name__} at {where}"

    def run(self, target, data: bytes) -> None:
        try:
            target(data)
        except Exception as e:
            sig = self.signature(e)
            if sig in self.seen:
                return
            self.seen.add(sig)
            self.crash_dir.mkdir(parents=True, exist_ok=True)
            path = self.crash_dir / f"{self.name}-{hashlib.sha1(data).hexdigest()[:16]}.bin"
            path.write_bytes(data)
            detail = " ".join(str(e).split())[:300]
            print(f"FUZZ-CRASH {self.name} | {sig} | {detail} | {path}", file=sys.stderr, flush=True)
            traceback.print_exc(limit=8)


def main(name: str, target, seeds=()) -> None:
    """``python -m fuzz.fuzz_X [libFuzzer flags] [CORPUS_DIR | INPUT_FILE...]``: an empty corpus dir gets
    the seeds; input files (a saved crash) are run once each."""
    import atheris
    dirs = [a for a in sys.argv[1:] if not a.startswith("-")]
    if dirs and not Path(dirs[0]).is_file():
        d = Path(dirs[0])
        d.mkdir(parents=True, exist_ok=True)
        if not any(d.iterdir()):
            for i, s in enumerate(seeds):
                (d / f"seed-{i:03d}").write_bytes(s)
    rec = Recorder(name)
    atheris.Setup(sys.argv, lambda data: rec.run(target, data))
    atheris.Fuzz()
