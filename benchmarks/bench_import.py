"""Episodes per second and peak memory of importing OpenVLA rollouts with hidden states.

    python benchmarks/bench_import.py [--episodes 200] [--lengths 20 40] [--features flat]

Writes a fixture of ``--episodes`` OpenVLA-layout episodes (7 x 4096 float32 hidden states per
step, ~115 KB, as OpenVLA records them) into a temporary folder, then runs in a fresh subprocess,
so that the peak resident memory is the importer's own:

(a) the constant: the interpreter with torch and the importers imported, after importing a
    one-step episode (lazy imports and first-use buffers), measured first in the same process;
(b) the import of the whole folder into a dataset (``import_openvla``).

It prints episodes/s of (b) and the peak RSS (``VmHWM``) after (a), when every episode has been
read and appended (before ``finalize``), and after (b), with the largest episode's size (its
``.pkl`` file, almost all hidden states), and checks the streaming bound: the growth over (a)
stays under 2 x the largest episode, plus, for the whole import, the fixed read buffer with
which ``finalize`` checksums the files (the storage's manifest). The machine is shared (2 cores for several
users): read the ratios, not the absolute speeds.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

_RUN = """
import json, sys, time
import torch
torch.set_num_threads(1)
from torchrl_tdqc.data.importers import import_openvla

def peak_mib():
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024

from torchrl_tdqc.data import storage
from torchrl_tdqc.data.writer import StreamingDatasetWriter

src, warm, out, features = sys.argv[1:5]
started = peak_mib()
import_openvla(warm, out + "-warm", features=features)  # lazy imports, first-use buffers
baseline = peak_mib()
streaming = {}
finalize = StreamingDatasetWriter.finalize

def timed_finalize(self, metadata=None):
    streaming["peak_mib"] = peak_mib()  # every episode read and appended; the layout not yet written
    return finalize(self, metadata)

StreamingDatasetWriter.finalize = timed_finalize
start = time.perf_counter()
summary = import_openvla(src, out, features=features)
seconds = time.perf_counter() - start
print(json.dumps({"started_mib": started, "baseline_mib": baseline, "streaming_mib": streaming["peak_mib"],
                  "peak_mib": peak_mib(), "seconds": seconds, "hash_chunk_mib": storage._CHUNK / 2**20,
                  "episodes": summary.metadata["num_episodes"], "steps": summary.metadata["num_steps"]}))
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=200)
    parser.add_argument("--lengths", type=int, nargs=2, default=(20, 40), help="episode length range (steps)")
    parser.add_argument("--features", default="flat", choices=["mean", "flat", "none"])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    from torchrl_tdqc.data.importers.fixtures import write_openvla_fixture

    tmp = Path(tempfile.mkdtemp(prefix="bench_import-"))
    try:
        start = time.perf_counter()
        tasks = 10
        write_openvla_fixture(tmp / "src", tasks=tasks, episodes_per_task=args.episodes // tasks,
                              lengths=tuple(args.lengths), hidden_dim=4096, top_k="logits", keep_arrays=False,
                              seed=args.seed)
        pkls = list((tmp / "src").glob("*.pkl"))
        largest = max(p.stat().st_size for p in pkls) / 2**20
        total = sum(p.stat().st_size for p in pkls) / 2**20
        print(f"fixture: {len(pkls)} episodes, {total:.0f} MiB of pickles, largest episode {largest:.1f} MiB "
              f"(lengths {args.lengths[0]}-{args.lengths[1]} steps, seed {args.seed}; written in "
              f"{time.perf_counter() - start:.0f} s)")
        write_openvla_fixture(tmp / "warm", tasks=1, episodes_per_task=1, lengths=(1, 1), hidden_dim=4096,
                              top_k="logits", keep_arrays=False, seed=args.seed)
        ok = True
        # glibc keeps freed buffers in its heap (its mmap threshold rises after the first large free); the
        # importer hands them back after each episode (malloc_trim). The second run pins the threshold at
        # 1 MiB, so the allocator keeps nothing either way: the two peaks should agree. The bound is
        # checked on the first (what a user gets).
        for label, env in (("default allocator", {}), ("MALLOC_MMAP_THRESHOLD_=1 MiB", {"MALLOC_MMAP_THRESHOLD_": "1048576"})):
            shutil.rmtree(tmp / "out", ignore_errors=True)
            shutil.rmtree(tmp / "out-warm", ignore_errors=True)
            run = json.loads(subprocess.run(
                [sys.executable, "-c", _RUN, str(tmp / "src"), str(tmp / "warm"), str(tmp / "out"), args.features],
                check=True, capture_output=True, text=True, env={**os.environ, **env}).stdout)
            out_mib = sum(p.stat().st_size for p in (tmp / "out").rglob("*") if p.is_file()) / 2**20
            baseline = run["baseline_mib"]
            streaming, growth = run["streaming_mib"] - baseline, run["peak_mib"] - baseline
            chunk = run["hash_chunk_mib"]
            print(f"[{label}] import (features={args.features}): {run['episodes']} episodes, {run['steps']} steps in "
                  f"{run['seconds']:.1f} s = {run['episodes'] / run['seconds']:.1f} episodes/s; dataset {out_mib:.0f} MiB")
            print(f"  peak RSS (VmHWM): the constant = python + torch + importers after importing a one-step episode "
                  f"{baseline:.0f} MiB (after the imports alone {run['started_mib']:.0f} MiB)")
            print(f"  streaming (all episodes read and appended): {run['streaming_mib']:.0f} MiB, growth "
                  f"{streaming:.1f} MiB = {streaming / largest:.2f} x the largest episode ({largest:.1f} MiB)")
            print(f"  whole import (with finalize: layout, checksums read in {chunk:.0f} MiB chunks): "
                  f"{run['peak_mib']:.0f} MiB, growth {growth:.1f} MiB; the whole input is {total:.0f} MiB")
            if not env:
                ok = streaming < 2 * largest and growth < 2 * largest + chunk
                print(f"  bound: streaming growth < 2 x largest episode = {2 * largest:.1f} MiB, and whole-import "
                      f"growth < that + the {chunk:.0f} MiB checksum buffer = {2 * largest + chunk:.1f} MiB: "
                      f"{'within' if ok else 'ABOVE'}")
        if not ok:
            sys.exit(1)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
