"""Training speed of the autoencoder and KARNet steps (MSE vs MS-SSIM), and the window loader against it.

    python benchmarks/train_speed.py                      # CPU, a synthetic dataset in a temp folder
    python benchmarks/train_speed.py --data data/hw       # a dataset from `karnet ingest`
    python benchmarks/train_speed.py --device cuda        # the same on a GPU
    python benchmarks/train_speed.py --image-size 64 --widths 16,32,64,64 --latent spatial   # --quick's AE

A step is forward, loss, backward and an Adam update on random frames (the speed does not depend on the
pixels). Steps are interleaved (MSE, MS-SSIM, MSE, ...) and each is compared with the MSE step just before
it (the median of those ratios), so a neighbour's load on a shared machine hits both sides alike. The loader is timed through the same DataLoader and shuffled row-group batches that
training uses, from a cold cache at the start of an epoch. Prints a Markdown block for benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch
import torch.nn.functional as F
from bench_env import load_average
from pytorch_msssim import ms_ssim as reference_ms_ssim

from karnet_data.format.dataset import open_dataset
from karnet_models.autoencoder import Autoencoder, AutoencoderConfig, Latent, widths_for
from karnet_models.karnet import Fusion, KARNet, KARNetConfig
from karnet_models.losses import ms_ssim
from karnet_models.training.loop import loader
from karnet_models.windows import Normaliser, WindowBatches, WindowDataset

LossFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
LOSSES: dict[str, LossFn] = {
    "mse": F.mse_loss,
    "msssim": lambda x, y: 1.0 - ms_ssim(x, y),
    "pytorch_msssim": lambda x, y: 1.0 - reference_ms_ssim(x, y, data_range=1.0),
}


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize()


def step_times(
    model: torch.nn.Module,
    make_loss: Callable[[LossFn], torch.Tensor],
    losses: list[str],
    reps: int,
    device: torch.device,
) -> dict[str, list[float]]:
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    times: dict[str, list[float]] = {name: [] for name in losses}
    for rep in range(reps + 1):  # the first round warms up kernels and the allocator
        for name in losses:
            if name == "pytorch_msssim" and rep > 2:
                continue  # 5x slower on CPU: a few rounds say enough
            _sync(device)
            start = time.perf_counter()
            loss = make_loss(LOSSES[name])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()  # type: ignore[no-untyped-call]
            optimizer.step()
            _sync(device)
            if rep > 0:
                times[name].append(time.perf_counter() - start)
    return times


def autoencoder_steps(
    config: AutoencoderConfig, batch: int, reps: int, device: torch.device, losses: list[str]
) -> dict[str, list[float]]:
    torch.manual_seed(0)
    model = Autoencoder(config).to(device)
    side = config.image_size
    frames = torch.rand(batch, 1, side, side, device=device)
    return step_times(model, lambda fn: fn(model(frames), frames), losses, reps, device)


def karnet_steps(
    config: AutoencoderConfig, batch: int, window: int, reps: int, device: torch.device, losses: list[str]
) -> dict[str, list[float]]:
    torch.manual_seed(0)
    model = KARNet(KARNetConfig(autoencoder=config, fusion=Fusion.EARLY)).to(device)
    side = config.image_size
    frames = torch.rand(batch, window, 1, side, side, device=device)
    states = torch.randn(batch, window, 4, device=device)

    def loss(fn: LossFn) -> torch.Tensor:
        predicted = model.predict_frames(frames, states, states)  # (B, T-1, 1, H, W)
        return fn(predicted.flatten(0, 1), frames[:, 1:].flatten(0, 1))

    return step_times(model, loss, losses, reps, device)


def loader_rate(
    data: Path, window: int, batch: int, workers: int, batches: int, device: torch.device, side: int
) -> float:
    """Windows per second from a cold cache at the start of an epoch (the slowest part of an epoch)."""
    dataset = open_dataset(data)
    windows = WindowDataset(
        dataset, "train", window=window, normaliser=Normaliser.from_dataset(dataset), image_size=side
    )
    order = WindowBatches(windows.groups(), batch, seed=0, shuffle=True)
    batches = min(batches, len(order))
    start = time.perf_counter()
    seen = 0
    for i, item in enumerate(loader(windows, order, workers, device)):
        item["frames"].to(device, non_blocking=True)
        seen += len(item["label"])
        if i + 1 == batches:
            break
    _sync(device)
    return seen / (time.perf_counter() - start)


def synthetic_dataset(root: Path, episodes: int, frames: int) -> Path:
    """Noisy textured frames (they decode slower than simulator frames: a pessimistic loader case)."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for tests/
    from tests.karnet_models.tiny_dataset import EpisodeSpec, write_tiny_dataset

    specs = tuple(EpisodeSpec(f"ep-{i:03d}", (("train", frames),)) for i in range(episodes))
    return write_tiny_dataset(root, (*specs, EpisodeSpec("val", (("val", 8),))), row_group_frames=256)


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    text = f"{cpu}, {os.cpu_count()} cores, torch {torch.__version__}, {torch.get_num_threads()} threads"
    if torch.cuda.is_available():
        text += f", GPU {torch.cuda.get_device_name()}"
    return text


def steps_table(
    args: argparse.Namespace, names: tuple[str, str], device: torch.device, losses: list[str]
) -> dict[str, float]:
    """Print the step table; return the images/s each MS-SSIM step consumes."""
    config = _autoencoder(args)
    ae = autoencoder_steps(config, args.ae_batch, args.reps, device, losses)
    km = karnet_steps(config, args.karnet_batch, args.window, args.reps, device, losses)
    print(f"load average after the steps: {load_average()}\n")
    print("| step | loss | median s/step | min s/step | images/s (median) | vs MSE step (paired median) |")
    print("|---|---|---|---|---|---|")
    consumed = {}
    sizes = (args.ae_batch, args.karnet_batch * args.window)
    for name, times, images in zip(names, (ae, km), sizes, strict=True):
        for loss, values in times.items():
            # each step against the MSE step just before it: a neighbour's load cancels out
            paired = statistics.median(v / m for v, m in zip(values, times["mse"], strict=False))
            med = statistics.median(values)
            print(f"| {name} | {loss} | {med:.3f} | {min(values):.3f} | {images / med:.0f} | {paired:.2f}x |")
        consumed[name] = images / statistics.median(times["msssim"])
    return consumed


def _autoencoder(args: argparse.Namespace) -> AutoencoderConfig:
    widths = tuple(int(w) for w in args.widths.split(",")) if args.widths else None
    return AutoencoderConfig(widths=widths_for(args.image_size, widths), latent=Latent(args.latent))


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument(
        "--data", type=Path, help="dataset folder (default: a synthetic one in a temp folder)"
    )
    parser.add_argument("--ae-batch", type=int, default=64)
    parser.add_argument("--karnet-batch", type=int, default=16, help="windows of --window frames")
    parser.add_argument("--window", type=int, default=4)
    parser.add_argument("--reps", type=int, default=6)
    parser.add_argument("--workers", type=int, nargs="*", default=[0, 2])
    parser.add_argument("--loader-batches", type=int, default=12)
    parser.add_argument("--no-reference", action="store_true", help="skip the pytorch_msssim step")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--image-size", type=int, default=256, choices=[256, 128, 64])
    parser.add_argument("--widths", help="autoencoder widths, e.g. 16,32,64,64 (default the paper's)")
    parser.add_argument("--latent", default="vector", choices=[m.value for m in Latent])
    parser.add_argument("--consumed", type=float, nargs=2, metavar=("AE", "KARNET"),
                        help="skip the steps: training's images/s (MS-SSIM) of the AE and KARNet steps")  # fmt: skip
    args = parser.parse_args()
    device = torch.device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    # pytorch_msssim asserts frames larger than 160 px
    reference = not args.no_reference and args.image_size > 160
    losses = ["mse", "msssim"] + (["pytorch_msssim"] if reference else [])

    print(f"## Training speed, {datetime.date.today()}, {args.device}\n\nMachine: {machine()}\n")
    config = _autoencoder(args)
    names = (
        f"autoencoder {config.image_size} px {config.latent}, batch {args.ae_batch}",
        f"KARNet early, {args.karnet_batch} windows x T={args.window}",
    )
    if args.consumed:
        consumed = dict(zip(names, args.consumed, strict=True))
    else:
        consumed = steps_table(args, names, device, losses)

    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or synthetic_dataset(Path(tmp) / "synthetic", episodes=4, frames=256)
        print(
            f"\nLoader on {data if args.data else 'a synthetic dataset (4 x 256 noisy 256x256 PNG frames)'}:\n"
        )
        print("| loader | workers | windows/s | frames/s | training consumes (MS-SSIM step) | margin |")
        print("|---|---|---|---|---|---|")
        for (name, rate_needed), window, batch in zip(
            consumed.items(), (1, args.window), (args.ae_batch, args.karnet_batch), strict=True
        ):
            needed = rate_needed / window  # windows/s
            for workers in args.workers:
                rate = loader_rate(data, window, batch, workers, args.loader_batches, device, args.image_size)
                print(f"| T={window}, batch {batch} | {workers} | {rate:.0f} | {rate * window:.0f} | "
                      f"{needed:.0f} windows/s ({name}) | {rate / needed:.1f}x |")  # fmt: skip


if __name__ == "__main__":
    main()
