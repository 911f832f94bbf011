"""s/step of KARNet's open-loop training on a frozen autoencoder: the loss on pixels against on latents.

One KARNet (late fusion) on the CPU profiles' autoencoder (64 px, widths 16-32-64-64, spatial latent),
a batch of 8 windows of 12 frames, the last 10 rolled out open loop (`TrainConfig` of
`experiment.profiles.OPEN_LOOP`), random frames; each loss's step is `training.stages.karnet_step`
itself, with the optimiser step. The two are timed in turn, twice each, after one untimed step, so a
change of load on a shared machine hits both; prints the median s/step of each and their ratio.

    python benchmarks/karnet_step.py [--steps 10] [--threads 1]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import platform
import statistics
import time

import torch
from bench_env import load_average

from karnet_models.experiment.profiles import CPU_AUTOENCODER, OPEN_LOOP
from karnet_models.karnet import Fusion, KARNet, KARNetConfig
from karnet_models.training.stages import karnet_step


def frozen_karnet() -> tuple[KARNet, torch.optim.Optimizer]:
    torch.manual_seed(0)
    net = KARNet(KARNetConfig(autoencoder=CPU_AUTOENCODER, fusion=Fusion.LATE))
    net.frozen_autoencoder = True
    net.autoencoder.requires_grad_(False)
    trained = [p for name, p in net.named_parameters() if not name.startswith("autoencoder.")]
    return net.train(), torch.optim.Adam(trained, lr=1e-3)


def seconds_per_step(latent: bool, steps: int) -> float:
    net, optimiser = frozen_karnet()
    step = karnet_step(dataclasses.replace(OPEN_LOOP, latent_loss=latent))
    shape = (OPEN_LOOP.batch_size, OPEN_LOOP.window)
    batch = {
        "frames": torch.randint(0, 255, (*shape, 1, 64, 64), dtype=torch.uint8),
        "state_c": torch.randn(*shape, 4),
        "state_p": torch.randn(*shape, 4),
    }

    def one() -> None:
        optimiser.zero_grad()
        step(net, batch).loss.backward()
        optimiser.step()

    one()  # untimed: allocations and kernels chosen
    start = time.perf_counter()
    for _ in range(steps):
        one()
    return (time.perf_counter() - start) / steps


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    times: dict[str, list[float]] = {"pixels": [], "latents": []}
    for _ in range(2):
        times["pixels"].append(seconds_per_step(False, args.steps))
        times["latents"].append(seconds_per_step(True, args.steps))
    pixels, latents = (statistics.median(times[k]) for k in ("pixels", "latents"))
    print(f"{datetime.datetime.now(datetime.UTC):%Y-%m-%d %H:%M} UTC, {platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}, {args.threads} thread(s), load {load_average()}")  # fmt: skip
    print(f"loss on pixels:  {pixels:.3f} s/step ({', '.join(f'{t:.3f}' for t in times['pixels'])})")
    print(f"loss on latents: {latents:.3f} s/step ({', '.join(f'{t:.3f}' for t in times['latents'])})")
    print(f"latents / pixels: {latents / pixels:.2f}")


if __name__ == "__main__":
    main()
