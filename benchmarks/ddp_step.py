"""The training step under torchrun (DDP) on N processes against 1, at the same global batch.

    python benchmarks/ddp_step.py                          # autoencoder at 64 px, 1 and 2 processes, CPU
    python benchmarks/ddp_step.py --model classifier       # the classifier head: all communication
    python benchmarks/ddp_step.py --processes 1 2 4 --device cuda --image-size 256 --batch 64

For each process count the script launches itself under `python -m torch.distributed.run --standalone`,
and every process runs the loop's own pieces (`distributed.sync_batchnorm`, `distributed.stepper` around
the stage's step function, Adam): forward and loss on its slice of the global batch, backward with DDP's
gradient all-reduce (and BatchNorm's statistics over the global batch), the optimiser step. Frames are
random (the speed does not depend on the pixels) and no data is loaded, so the figure is the step and its
communication alone. A step's time is the slowest rank's; the table gives the median and the minimum over
`--reps` steps after `--warmup`. Prints a Markdown block for benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from bench_env import load_average


def _worker(args: argparse.Namespace) -> None:
    """One rank: time `reps` steps; rank 0 writes the per-step times (the slowest rank's) to --out."""
    import torch.distributed as dist

    from karnet_models.autoencoder import Autoencoder, AutoencoderConfig, widths_for
    from karnet_models.classifier import ActionClassifier, ClassifierConfig, ClassifierInput
    from karnet_models.losses import Loss
    from karnet_models.training import distributed
    from karnet_models.training.config import TrainConfig
    from karnet_models.training.loop import deterministic, resolve_device
    from karnet_models.training.stages import autoencoder_step, classifier_step

    torch.set_num_threads(args.threads)
    device = resolve_device(args.device)
    place = distributed.init(device)
    distributed.check_batch(args.batch, place)
    deterministic(0)
    per = args.batch // place.world
    model: torch.nn.Module
    if args.model == "ae":
        config = AutoencoderConfig(widths=widths_for(args.image_size, None))
        model = Autoencoder(config)
        step_fn = autoencoder_step(TrainConfig(loss=Loss(args.loss)))
        side = args.image_size
        frames = torch.randint(0, 256, (per, 1, 1, side, side), dtype=torch.uint8)
        batch = {"frames": frames, "state_c": torch.zeros(per, 1, 4), "state_p": torch.zeros(per, 1, 4)}
    else:
        model = ActionClassifier(ClassifierConfig(input=ClassifierInput.EKF, in_features=32))
        step_fn = classifier_step(torch.ones(9))
        batch = {"features": torch.randn(per, 32), "label": torch.randint(0, 9, (per,))}
    model = distributed.sync_batchnorm(model.to(device), device, place)
    model.train()
    optimizer = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    step = distributed.stepper(model, step_fn, device, place)
    times = []
    for i in range(args.warmup + args.reps):
        _sync(device)
        start = time.perf_counter()
        result = step(batch)
        optimizer.zero_grad(set_to_none=True)
        result.loss.backward()  # type: ignore[no-untyped-call]
        optimizer.step()
        float(result.loss.detach())  # the loop reads the loss every step
        _sync(device)
        if i >= args.warmup:
            times.append(time.perf_counter() - start)
    slowest = torch.tensor(times, dtype=torch.float64)
    if place.world > 1:
        slowest = slowest.to(device)
        dist.all_reduce(slowest, op=dist.ReduceOp.MAX)
    if place.main:
        Path(args.out).write_text(json.dumps({"times": slowest.cpu().tolist(), "world": place.world}))
    distributed.close()


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def _launch(args: argparse.Namespace, processes: int, out: Path) -> list[float]:
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", str(processes),
        __file__, "--worker", "--out", str(out), "--model", args.model, "--device", args.device,
        "--batch", str(args.batch), "--image-size", str(args.image_size), "--loss", args.loss,
        "--threads", str(args.threads), "--warmup", str(args.warmup), "--reps", str(args.reps),
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": str(args.threads)}
    subprocess.run(command, env=env, check=True, stdout=subprocess.DEVNULL)
    times: list[float] = json.loads(out.read_text())["times"]
    return times


def _machine(device: str) -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    text = f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}"
    if device == "cuda" and torch.cuda.is_available():
        text += f", {torch.cuda.device_count()} x {torch.cuda.get_device_name()}"
    return text


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--model", default="ae", choices=["ae", "classifier"])
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--processes", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--batch", type=int, default=32, help="the global batch")
    parser.add_argument("--image-size", type=int, default=64, choices=[256, 128, 64, 32])
    parser.add_argument("--loss", default="mse", choices=["mse", "msssim"])
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads of each process")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--out", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        _worker(args)
        return
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.processes:
            times = _launch(args, n, Path(tmp) / f"{n}.json")
            rows.append((n, statistics.median(times), min(times)))
    base = rows[0][1]
    what = f"{args.model}" + (f" {args.image_size} px, {args.loss}" if args.model == "ae" else " (ekf input)")
    print(f"DDP step, {what}, global batch {args.batch}, {args.device}, {args.threads} thread(s) per process")
    print(f"{_machine(args.device)}; load average after: {load_average()}\n")
    print(
        f"| processes | batch per process | median s/step | min s/step | samples/s | vs {rows[0][0]} process(es) |"
    )
    print("|---|---|---|---|---|---|")
    for n, median, fastest in rows:
        print(f"| {n} | {args.batch // n} | {median:.4f} | {fastest:.4f} | {args.batch / median:.0f} | "
              f"{base / median:.2f}x |")  # fmt: skip


if __name__ == "__main__":
    main()
