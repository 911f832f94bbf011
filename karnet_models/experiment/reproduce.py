"""The paper's comparison on the built-in data: does fusing the EKF state help, and where?

For each seed: pre-train the autoencoder, train KARNet with fusion none / late / early from it, train a
classifier on each frozen KARNet, and two baselines (the EKF states alone; the autoencoder latent l_t
alone). Everything is scored on the test split of one dataset, which the caller built with karnet_data's
build API (`karnet reproduce` builds the highway one, or reuses it when its recipe id matches): the model
library never runs ingest. The seed varies model initialisation and data order, never the data.

`run_experiment` returns the results as plain data; `karnet_models.experiment.report` writes them for people.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from karnet_data.config import to_dict
from karnet_data.format.dataset import open_dataset
from karnet_models.classifier import ClassifierInput
from karnet_models.evaluate import evaluate_classifier
from karnet_models.karnet import Fusion, KARNet, KARNetConfig
from karnet_models.losses import ms_ssim
from karnet_models.training.config import BEST_CHECKPOINT, Stage, TrainConfig
from karnet_models.training.loop import ProgressFn, loader, resolve_device
from karnet_models.training.run_folder import load_checkpoint, load_weights, read_run_config
from karnet_models.training.stages import Runtime, train_autoencoder, train_classifier, train_karnet
from karnet_models.windows import WindowBatches, WindowDataset

log = logging.getLogger(__name__)

FUSIONS = (Fusion.NONE, Fusion.LATE, Fusion.EARLY)
BASELINES = {"ekf_only": ClassifierInput.EKF, "latent_only": ClassifierInput.LATENT}
METRICS = ("accuracy", "balanced_accuracy", "macro_f1")


@dataclass(frozen=True, kw_only=True)
class ExperimentConfig:
    seeds: int = 5
    ae: TrainConfig = TrainConfig(epochs=10, batch_size=64)
    karnet: TrainConfig = TrainConfig(epochs=10, batch_size=16)
    classifier: TrainConfig = TrainConfig(epochs=10, batch_size=64)
    eval_batch_size: int = 32


# Minutes on a 2-core CPU (with a small dataset): a few dozen steps per stage, 2 seeds.
QUICK = ExperimentConfig(
    seeds=2,
    ae=TrainConfig(epochs=None, max_steps=40, batch_size=16, lr=2e-3),
    karnet=TrainConfig(epochs=None, max_steps=25, batch_size=4, lr=1e-3),
    classifier=TrainConfig(epochs=None, max_steps=30, batch_size=16, lr=2e-3),
    eval_batch_size=32,
)

Notify = Callable[[str], None]


def with_seed(config: TrainConfig, seed: int) -> TrainConfig:
    return dataclasses.replace(config, seed=seed)


@torch.no_grad()
def next_frame_msssim(run_dir: Path, data: Path, *, split: str, batch_size: int, runtime: Runtime) -> float:
    """Mean MS-SSIM of KARNet's predicted frames 2..T against the true ones over a split's windows."""
    config = read_run_config(run_dir, expect=Stage.KARNET, flag="--karnet")
    model = KARNet(config.karnet or KARNetConfig())
    load_weights(model, load_checkpoint(run_dir, BEST_CHECKPOINT), run_dir)
    device = resolve_device(runtime.device)
    model.to(device).eval()
    windows = WindowDataset(
        open_dataset(data), split, window=config.train.window, normaliser=config.data.normaliser
    )
    windows.require(1, "scoring predicted frames")
    total, count = 0.0, 0
    batches = WindowBatches(windows.groups(), batch_size, seed=0, shuffle=False)
    for batch in loader(windows, batches, runtime.workers, device):
        frames = batch["frames"].to(device).float().div_(255.0)  # (B, T, 1, H, W)
        predicted = model.predict_frames(frames, batch["state_c"].to(device), batch["state_p"].to(device))
        truth = frames[:, 1:].flatten(0, 1)
        scores = torch.stack(
            [ms_ssim(p[None], t[None]) for p, t in zip(predicted.flatten(0, 1), truth, strict=True)]
        )
        total += float(scores.sum())
        count += len(scores)
    return total / count


def _scores(report: dict[str, Any]) -> dict[str, Any]:
    return {m: report[m] for m in METRICS} | {"confusion_matrix": report["confusion_matrix"]}


def run_seed(
    seed: int,
    config: ExperimentConfig,
    data: Path,
    runs: Path,
    runtime: Runtime,
    notify: Notify,
    progress: Callable[[str], ProgressFn | None],
) -> dict[str, Any]:
    """Every model of one seed; returns test scores per fusion mode and baseline."""
    ae_dir = runs / "ae"
    notify(f"seed {seed}: autoencoder")
    train_autoencoder(
        data,
        ae_dir,
        train=with_seed(config.ae, seed),
        runtime=runtime,
        on_progress=progress(f"seed {seed} ae"),
    )
    results: dict[str, Any] = {"fusion": {}, "baselines": {}}
    for fusion in FUSIONS:
        k_dir, c_dir = runs / f"karnet-{fusion}", runs / f"classifier-{fusion}"
        notify(f"seed {seed}: KARNet fusion {fusion}, then its classifier")
        train_karnet(
            data, k_dir, ae=ae_dir, fusion=fusion, train=with_seed(config.karnet, seed),
            runtime=runtime, on_progress=progress(f"seed {seed} karnet {fusion}"),
        )  # fmt: skip
        train_classifier(
            data, c_dir, karnet=k_dir, input=ClassifierInput.KARNET, train=with_seed(config.classifier, seed),
            runtime=runtime, on_progress=progress(f"seed {seed} classifier {fusion}"),
        )  # fmt: skip
        report = evaluate_classifier(
            c_dir, data, split="test", batch_size=config.eval_batch_size, runtime=runtime
        )
        msssim = next_frame_msssim(
            k_dir, data, split="test", batch_size=config.eval_batch_size, runtime=runtime
        )
        results["fusion"][str(fusion)] = _scores(report) | {"msssim": msssim}
    for name, kind in BASELINES.items():
        notify(f"seed {seed}: baseline {name}")
        c_dir = runs / f"classifier-{name}"
        parent = runs / "karnet-none" if kind is ClassifierInput.LATENT else None
        train_classifier(
            data, c_dir, karnet=parent, input=kind, train=with_seed(config.classifier, seed),
            runtime=runtime, on_progress=progress(f"seed {seed} {name}"),
        )  # fmt: skip
        report = evaluate_classifier(
            c_dir, data, split="test", batch_size=config.eval_batch_size, runtime=runtime
        )
        results["baselines"][name] = _scores(report)
    return results


def _aggregate(per_seed: list[dict[str, Any]], group: str, name: str) -> dict[str, Any]:
    keys = [*METRICS, "msssim"] if group == "fusion" else list(METRICS)
    out: dict[str, Any] = {}
    for key in keys:
        values = [float(s[group][name][key]) for s in per_seed]
        out[f"{key}_per_seed"] = values
        out[f"{key}_mean"] = float(np.mean(values))
        out[f"{key}_std"] = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    out["confusion_matrix_sum"] = np.sum(
        [s[group][name]["confusion_matrix"] for s in per_seed], axis=0
    ).tolist()
    return out


def conclusion(fusion: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Whether early > late > none held in mean test accuracy, and whether each gap exceeds the spread."""
    mean = {m: fusion[m]["accuracy_mean"] for m in fusion}
    std = {m: fusion[m]["accuracy_std"] for m in fusion}
    order_held = mean["early"] > mean["late"] > mean["none"]
    gaps = {}
    for a, b in (("early", "late"), ("late", "none"), ("early", "none")):
        gap = mean[a] - mean[b]
        gaps[f"{a}-{b}"] = {"gap": gap, "exceeds_spread": abs(gap) > max(std[a], std[b])}
    ranking = sorted(mean, key=lambda m: -mean[m])
    words = " > ".join(f"{m} ({100 * mean[m]:.1f} ± {100 * std[m]:.1f} %)" for m in ranking)
    beyond = [k for k, v in gaps.items() if v["exceeds_spread"]]
    sentence = (
        f"Mean test accuracy ranks {words}: the paper's order early > late > none "
        f"{'held' if order_held else 'did not hold'}. "
        + (
            f"The gaps that exceed the spread across seeds: {', '.join(beyond)}."
            if beyond
            else "No gap between modes exceeds the spread across seeds."
        )
    )
    return {"order_early_late_none_held": order_held, "gaps": gaps, "sentence": sentence}


def run_experiment(
    config: ExperimentConfig,
    data: Path,
    out: Path,
    *,
    runtime: Runtime,
    notify: Notify | None = None,
    progress: Callable[[str], ProgressFn | None] | None = None,
) -> dict[str, Any]:
    """Train and score every model of every seed on the dataset `data` into OUT/runs; results.json's data."""
    say = notify or log.info
    bars = progress or (lambda _: None)
    ds = open_dataset(data)  # a DatasetError names the folder before any training starts
    per_seed = []
    for seed in range(config.seeds):
        runs = out / "runs" / f"seed-{seed}"
        shutil.rmtree(runs, ignore_errors=True)  # a rerun trains afresh: same arguments, same numbers
        per_seed.append(run_seed(seed, config, data, runs, runtime, say, bars))
    fusion = {str(m): _aggregate(per_seed, "fusion", str(m)) for m in FUSIONS}
    baselines = {name: _aggregate(per_seed, "baselines", name) for name in BASELINES}
    return {
        "seeds": config.seeds,
        "experiment": to_dict(config),
        "device": runtime.device,
        "dataset": {**ds.summary(), "recipe": ds.provenance},
        "versions": {"torch": torch.__version__, **ds.provenance["versions"]},
        "fusion": fusion,
        "baselines": baselines,
        "conclusion": conclusion(fusion),
        "per_seed": per_seed,
    }
