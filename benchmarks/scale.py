"""Scaling on Ray on this machine: speed-up of 2 workers over 1, scheduling overhead, driver peak memory.

    python benchmarks/scale.py [--repeats 3] [--views 42] [--infer-proposals classical] [--skip onboard,infer]

1. Onboarding the 4 models of scenes/assets (soup can, cereal box, mug, bracket) with the default settings:
   serial (no Ray, Cycles on all cores) and on a local Ray runtime with 1 and 2 workers (one task per model,
   one Cycles thread per task). Target: 2 workers >= 1.6x faster than 1.
2. infer-bop on 8 images of a synthetic BOP dataset (tests/helpers/synthetic_bop.py, efficientnet_lite0
   bank), serial and with 1 and 2 Ray actors.
3. Scheduling overhead: a no-op Ray task (reused worker, and a fresh worker process as onboarding uses with
   max_calls=1) and a no-op actor call, per call.

Every run is a subprocess starting its own Ray runtime; wall times exclude Ray's start-up (printed apart).
CPU-seconds are those of the run's whole process tree (driver, Ray's daemons, workers), sampled with psutil
every 0.1 s (a process that exits loses at most its last 0.1 s), Ray start-up included.
The load average before and after each run is printed beside it: on a shared machine other jobs compete.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
ASSETS = REPO / "scenes" / "assets"
MODELS = ["soup_can.ply", "cereal_box.ply", "mug.ply", "bracket.ply"]
IMAGES = 8


class TreeCpu:
    """CPU-seconds of this process and all its descendants, sampled in a thread (psutil)."""

    def __init__(self, period: float = 0.1):
        import threading

        import psutil

        self.root, self.period, self.seconds = psutil.Process(), period, {}
        self.stopped = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def sample(self) -> None:
        import psutil

        for process in [self.root, *self.root.children(recursive=True)]:
            try:
                times = process.cpu_times()
            except psutil.Error:
                continue
            self.seconds[process.pid] = times.user + times.system

    def _run(self) -> None:
        while not self.stopped.wait(self.period):
            self.sample()

    def total(self) -> float:
        self.sample()
        self.stopped.set()
        return sum(self.seconds.values())


def child_onboard(args) -> dict:
    from blender_addon.core.config import OnboardConfig
    from blender_addon.core.onboard import onboard_steps
    from blender_addon.core.onboard_ray import onboard_steps_ray
    from blender_addon.core.steps import run_steps
    from blender_addon.terminal import quiet_stdout

    models = [ASSETS / name for name in MODELS]
    out = Path(tempfile.mkdtemp(prefix="scale-onboard-")) / "pack"
    config = OnboardConfig(views=args.views)
    with quiet_stdout():
        if args.workers == 0:
            start = time.perf_counter()
            run_steps(onboard_steps(models, out, config))
            return {"wall": time.perf_counter() - start, "startup": 0.0}
        import ray

        start = time.perf_counter()
        ray.init(address="local", num_cpus=args.workers, include_dashboard=False, log_to_driver=False)
        started = time.perf_counter()
        run_steps(onboard_steps_ray(models, out, config, workers=args.workers))
        wall = time.perf_counter() - started
        ray.shutdown()
    return {"wall": wall, "startup": started - start}


def synthetic_dataset(folder: Path) -> tuple[Path, Path]:
    """8 test images of two boxes and a bank from the dataset's own train_pbr templates (as the tests make)."""
    sys.path.insert(0, str(REPO / "tests"))
    import numpy as np
    from helpers.synthetic_bop import write_test_split, write_train_pbr

    from cnos_runtime.bank import build_bank, save_bank
    from cnos_runtime.descriptors import build_descriptor
    from cnos_runtime.pack import load_pack
    from cnos_runtime.pbr_templates import PbrTemplateConfig, write_pbr_pack

    root = folder / "synth"
    rng = np.random.default_rng(5)
    write_train_pbr(root, rng, colour_by_image=False)
    write_test_split(root, rng, images=IMAGES)
    pack = write_pbr_pack(root, folder / "pack", config=PbrTemplateConfig(views=12, resolution=64), progress=False)
    bank = save_bank(build_bank(load_pack(pack), build_descriptor("efficientnet_lite0"), progress=False),
                     folder / "bank.safetensors")
    return root, bank


def child_infer(args) -> dict:
    from cnos_runtime.cli import build_parser, main

    build_parser()  # imports every command's modules (torch, ...) before the clock starts
    out = Path(tempfile.mkdtemp(prefix="scale-infer-"))
    argv = ["infer-bop", str(args.dataset), "--bank", str(args.bank), "--proposals", args.infer_proposals,
            "--method", "scale", "--out", str(out)]
    if args.workers == 0:
        start = time.perf_counter()
        assert main(argv) == 0
        return {"wall": time.perf_counter() - start, "startup": 0.0}
    import ray

    start = time.perf_counter()
    ray.init(address="local", num_cpus=args.workers, include_dashboard=False, log_to_driver=False)
    started = time.perf_counter()
    assert main([*argv, "--ray", "--workers", str(args.workers)]) == 0
    wall = time.perf_counter() - started
    ray.shutdown()
    return {"wall": wall, "startup": started - start}


def child_overhead(args) -> dict:
    import ray

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)

    def noop():
        return None

    reused = ray.remote(num_cpus=1)(noop)
    fresh = ray.remote(num_cpus=1, max_calls=1)(noop)

    @ray.remote(num_cpus=0)
    class Noop:
        def call(self):
            return None

    def per_call(submit, count: int) -> float:
        ray.get(submit())  # warm: a worker exists
        times = []
        for _ in range(count):
            start = time.perf_counter()
            ray.get(submit())
            times.append(time.perf_counter() - start)
        return statistics.median(times)

    actor = Noop.remote()
    figures = {"task (reused worker)": per_call(reused.remote, 50),
               "task (fresh worker, max_calls=1)": per_call(fresh.remote, 10),
               "actor call": per_call(actor.call.remote, 100)}
    start = time.perf_counter()
    ray.get([reused.remote() for _ in range(200)])
    figures["task throughput (200 at once), per task"] = (time.perf_counter() - start) / 200
    ray.shutdown()
    return {"overhead": figures, "wall": 0.0, "startup": 0.0}


def measure(kind: str, workers: int, extra: list[str]) -> dict:
    """Run one configuration in a subprocess: its JSON figures, CPU-seconds of its process tree, load."""
    load_before = os.getloadavg()[0]
    result = subprocess.run([sys.executable, __file__, "--child", kind, "--workers", str(workers), *extra],
                            capture_output=True, text=True, check=False, env={**os.environ, "PYTHONPATH": str(REPO)})
    if result.returncode != 0:
        raise SystemExit(f"{kind} with {workers} worker(s) failed:\n{result.stderr[-3000:]}")
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    figures["load"] = (load_before, os.getloadavg()[0])
    return figures


def report(title: str, kind: str, repeats: int, extra: list[str]) -> None:
    print(f"\n{title} (medians of {repeats})")
    walls = {}
    for workers, label in ((0, "serial, no Ray"), (1, "Ray, 1 worker"), (2, "Ray, 2 workers")):
        runs = [measure(kind, workers, extra) for _ in range(repeats)]
        walls[workers] = statistics.median(run["wall"] for run in runs)
        cpu = statistics.median(run["cpu"] for run in runs)
        startup = statistics.median(run["startup"] for run in runs)
        memory = statistics.median(run["driver_peak_mb"] for run in runs)
        loads = ", ".join(f"{a:.1f}->{b:.1f}" for a, b in (run["load"] for run in runs))
        start = f"{startup:4.1f} s" if workers else "   - "
        print(f"  {label:16s} wall {walls[workers]:7.1f} s  CPU {cpu:7.1f} s  Ray start {start}  "
              f"driver peak {memory:6.0f} MB  load avg {loads}")
    print(f"  speed-up of 2 workers over 1: {walls[1] / walls[2]:.2f}x; 2 workers over serial: "
          f"{walls[0] / walls[2]:.2f}x")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--views", type=int, default=42)
    parser.add_argument("--infer-proposals", default="classical", choices=("classical", "gt"))
    parser.add_argument("--skip", default="", help="comma-separated: onboard, infer, overhead")
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--workers", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--dataset", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--bank", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        cpu = TreeCpu()
        figures = {"onboard": child_onboard, "infer": child_infer, "overhead": child_overhead}[args.child](args)
        figures["cpu"] = cpu.total()
        figures["driver_peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(figures))
        return
    skip = set(args.skip.split(","))
    print(f"{os.cpu_count()} CPUs; load average {os.getloadavg()[0]:.1f} at the start")
    if "overhead" not in skip:
        figures = measure("overhead", 2, [])
        print("\nScheduling overhead per call (median; local Ray, 2 CPUs)")
        for name, seconds in figures["overhead"].items():
            print(f"  {name:42s} {seconds * 1000:8.2f} ms")
        print(f"  (load avg {figures['load'][0]:.1f}->{figures['load'][1]:.1f})")
    if "onboard" not in skip:
        report(f"Onboarding 4 models, {args.views} views, default render settings", "onboard", args.repeats,
               ["--views", str(args.views)])
    if "infer" not in skip:
        with tempfile.TemporaryDirectory() as folder:
            dataset, bank = synthetic_dataset(Path(folder))
            report(f"infer-bop on {IMAGES} images, {args.infer_proposals} proposals, efficientnet_lite0", "infer",
                   args.repeats, ["--dataset", str(dataset), "--bank", str(bank),
                                  "--infer-proposals", args.infer_proposals])


if __name__ == "__main__":
    main()
