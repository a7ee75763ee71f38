"""A/B timing of the compiled kernel against another version of it, in one process.

On a shared machine whose speed swings by 2x within minutes, two benchmark runs one after
the other compare the machine more than the code.  This runs both kernels on the same
simulator from the same state, alternating, and compares process times::

    git show 389d506:servo/kernel.py > /tmp/kernel_old.py
    python -m twin.kernel_ab /tmp/kernel_old.py --reps 10

The other file is loaded as its own module (``kernel_other``) and must take the same
arguments as this checkout's ``servo.kernel.run`` (its imports resolve against this
checkout's ``servo.dynamics``).  The motion: 5 s of the benchmark's sines
(:func:`twin.bench.reference`) on the suite, computed torque, magnetic surrogate held.
"""

from __future__ import annotations

import argparse
import importlib.util
import sys
import time
from pathlib import Path
from types import ModuleType

import numpy as np

import servo.kernel as current
import servo.sim as S
from twin import bench
from twin.config import load_suite

REPO = Path(__file__).resolve().parent.parent
STATE = ("q", "qd", "z", "tau_prev", "cstate", "enc_hold", "status", "modes")


def load_other(path: Path) -> ModuleType:
    spec = importlib.util.spec_from_file_location("kernel_other", path)
    if spec is None or spec.loader is None:
        raise SystemExit(f"kernel_ab: cannot load {path}")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["kernel_other"] = mod
    spec.loader.exec_module(mod)
    if not hasattr(mod, "STAGE_ALL"):
        # a kernel from before the Plant boundary: no stages, no exchange arrays
        fused = mod.run

        def run(*args):
            return fused(*args[:-4])

        shim = ModuleType("kernel_other_shim")
        shim.__dict__.update(mod.__dict__)
        shim.run = run  # type: ignore[attr-defined]
        shim.STAGE_ALL = 7  # type: ignore[attr-defined]
        return shim
    return mod


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m twin.kernel_ab", description=__doc__.split("\n")[0]
    )
    ap.add_argument("other", type=Path, help="another servo/kernel.py")
    ap.add_argument("--reps", type=int, default=8)
    ap.add_argument("--config", type=Path, default=REPO / "configs" / "suite.toml")
    args = ap.parse_args(argv)
    if not args.other.is_file() or args.reps < 1:
        print("kernel_ab: give an existing kernel file and --reps >= 1", file=sys.stderr)
        return 2
    other = load_other(args.other)
    cfg = load_suite(args.config)
    sim = S.simulator_for(cfg, mode="ctc", joints=bench.reference(np.zeros(1))[0, :, :, 0])
    refs = bench.reference_blocks(cfg, 5.0)
    block = refs[0].shape[0]
    sim_s = sum(r.shape[0] for r in refs) * cfg.servo.period_s
    kernels = {"this": current, "other": other}
    factors: dict[str, list[float]] = {name: [] for name in kernels}
    finals: dict[str, np.ndarray] = {}
    try:
        for k in kernels.values():  # compile or load both before timing
            S.K = k
            sim.run(sim.hold_reference(block), log_every=0)
        start = {n: getattr(sim, n).copy() for n in STATE}
        for rep in range(args.reps):
            order = list(kernels.items())
            for name, k in order if rep % 2 == 0 else order[::-1]:  # ABBA: no first's bias
                for n in STATE:
                    getattr(sim, n)[...] = start[n]
                sim.time_s = 0.0
                S.K = k
                t0 = time.process_time()
                for r in refs:
                    sim.run(r, log_every=0)
                factors[name].append(sim_s / (time.process_time() - t0))
                finals[name] = np.concatenate([sim.q.ravel(), sim.qd.ravel()])
    finally:
        S.K = current
    for name, f in factors.items():
        print(
            f"{name:5s} real-time factor median {np.median(f):.0f}, max {max(f):.0f}: "
            + " ".join(f"{x:.0f}" for x in f)
        )
    print(f"this / other (medians): {np.median(factors['this']) / np.median(factors['other']):.3f}")
    diff = np.abs(finals["this"] - finals["other"]).max()
    print(f"largest difference of the final states (q, qdot): {diff:.3g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
