"""The paper's comparison on the built-in data: does fusing the EKF state help, and where?

For each seed: pre-train the autoencoder; for each state form (`ego`, `paper`) train KARNet with fusion
late and early from it (fusion none reads no state: trained once, shared by both forms); train a
classifier on each frozen KARNet; and the baselines: the EKF states alone (per state form), the
autoencoder latent l_t alone, and the majority class. Everything is scored on the test split of one
dataset, given as a folder (`recipes.dataset_for` builds the highway one, or reuses it when its recipe id
matches). The seed varies model initialisation and data order, never the data. The settings are a
profile (`profiles`).

`run_experiment` returns the results as plain data; `karnet_models.experiment.report` writes them for people.
"""

from __future__ import annotations

import dataclasses
import logging
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from karnet_data.config import to_dict
from karnet_data.format.dataset import open_dataset
from karnet_models.autoencoder import Autoencoder
from karnet_models.classifier import ClassifierInput
from karnet_models.evaluate import evaluate_classifier
from karnet_models.experiment.profiles import PAPER, QUICK, STANDARD, ExperimentConfig
from karnet_models.experiment.stats import PAIRS, order_sentence, paired_differences
from karnet_models.karnet import Fusion, KARNet, KARNetConfig
from karnet_models.quality import autoencoder_quality, karnet_quality, mean_train_frame
from karnet_models.training.config import BEST_CHECKPOINT, Stage, TrainConfig
from karnet_models.training.loop import ProgressFn, resolve_device
from karnet_models.training.run_folder import load_checkpoint, load_weights, read_run_config
from karnet_models.training.stages import Runtime, train_autoencoder, train_classifier, train_karnet
from karnet_models.windows import StateForm

__all__ = ["PAPER", "QUICK", "STANDARD", "ExperimentConfig", "run_experiment"]

log = logging.getLogger(__name__)

FUSIONS = (Fusion.NONE, Fusion.LATE, Fusion.EARLY)
METRICS = ("balanced_accuracy", "macro_f1", "accuracy")  # the headline first

Notify = Callable[[str], None]
Progress = Callable[[str], ProgressFn | None]


def with_seed(config: TrainConfig, seed: int) -> TrainConfig:
    return dataclasses.replace(config, seed=seed)


def _scores(report: dict[str, Any]) -> dict[str, Any]:
    return {m: report[m] for m in METRICS} | {"confusion_matrix": report["confusion_matrix"]}


class _Seed:
    """The runs of one seed, in OUT/runs/seed-N/<run>."""

    def __init__(
        self,
        seed: int,
        config: ExperimentConfig,
        data: Path,
        runs: Path,
        runtime: Runtime,
        progress: Progress,
    ) -> None:
        self.seed, self.config, self.data, self.runs = seed, config, data, runs
        self.runtime, self.progress = runtime, progress
        self.predictions: dict[str, list[int]] = {}
        self.true: list[int] = []
        self.majority: dict[str, Any] = {}
        self.mean_frame: torch.Tensor | None = None  # the mean train frame, the MS-SSIM floor

    def _train(self, config: TrainConfig) -> TrainConfig:
        return with_seed(config, self.seed)

    def classify(self, name: str, **options: Any) -> dict[str, Any]:
        """Train classifier-<name>, score it on the test split, keep its per-window predictions."""
        run = self.runs / f"classifier-{name}"
        train_classifier(
            self.data, run, train=self._train(self.config.classifier), class_weights=self.config.class_weights,
            runtime=self.runtime, on_progress=self.progress(f"seed {self.seed} classifier {name}"), **options,
        )  # fmt: skip
        report = evaluate_classifier(
            run, self.data, split="test", batch_size=self.config.eval_batch_size, runtime=self.runtime
        )
        self.predictions[name] = report["predicted"]
        self.true, self.majority = report["true"], report["majority_class"]
        return _scores(report)

    def autoencoder(self) -> tuple[Path, dict[str, float]]:
        run = self.runs / "ae"
        train_autoencoder(
            self.data, run, train=self._train(self.config.ae), model=self.config.autoencoder,
            runtime=self.runtime, on_progress=self.progress(f"seed {self.seed} ae"),
        )  # fmt: skip
        model = Autoencoder(self.config.autoencoder)
        load_weights(model, load_checkpoint(run, BEST_CHECKPOINT), run)
        model.to(resolve_device(self.runtime.device))
        quality = autoencoder_quality(
            model, self.data, "test", max_frames=self.config.quality_windows, mean_frame=self.mean_frame
        )
        return run, {
            "msssim": float(quality["msssim_mean"]),
            "mean_frame_msssim": float(quality["mean_frame_msssim"]),
        }

    def karnet(self, ae: Path, fusion: Fusion, state: StateForm) -> tuple[Path, dict[str, float]]:
        run = (
            self.runs / f"karnet-{fusion}"
            if fusion is Fusion.NONE
            else self.runs / f"karnet-{fusion}-{state}"
        )
        train_karnet(
            self.data, run, ae=ae, fusion=fusion, state=state, train=self._train(self.config.karnet),
            runtime=self.runtime, on_progress=self.progress(f"seed {self.seed} karnet {fusion} {state}"),
        )  # fmt: skip
        config = read_run_config(run, expect=Stage.KARNET, flag="--karnet")
        model = KARNet(config.model_of(KARNetConfig))
        load_weights(model, load_checkpoint(run, BEST_CHECKPOINT), run)
        model.to(resolve_device(self.runtime.device))
        quality = karnet_quality(
            model, self.data, "test", window=config.train.window, normaliser=config.data.normaliser,
            max_windows=self.config.quality_windows, mean_frame=self.mean_frame,
        )  # fmt: skip
        keys = ("msssim_mean", "copy_last_msssim", "mean_frame_msssim")
        return run, {("msssim" if k == "msssim_mean" else k): float(quality[k]) for k in keys}

    def run(self, notify: Notify) -> dict[str, Any]:
        """Every model of the seed; test scores per state form and fusion mode, and per baseline."""
        notify(f"seed {self.seed}: autoencoder")
        self.mean_frame = mean_train_frame(self.data, self.config.autoencoder.image_size)
        ae, ae_quality = self.autoencoder()
        results: dict[str, Any] = {"fusion_by_state": {}, "baselines": {}, "autoencoder": ae_quality}
        shared: dict[str, Any] = {}
        for state in self.config.states:
            by_mode = results["fusion_by_state"].setdefault(str(state), {})
            for fusion in FUSIONS:
                if fusion is Fusion.NONE and shared:  # images only: the same run for every state form
                    by_mode[str(fusion)] = shared
                    continue
                notify(f"seed {self.seed}: KARNet fusion {fusion} ({state} state), then its classifier")
                run, quality = self.karnet(ae, fusion, state)
                name = str(fusion) if fusion is Fusion.NONE else f"{fusion}-{state}"
                by_mode[str(fusion)] = self.classify(name, karnet=run, input=ClassifierInput.KARNET) | quality
                shared = by_mode[str(fusion)] if fusion is Fusion.NONE else shared
            notify(f"seed {self.seed}: baseline EKF states alone ({state})")
            results["baselines"][f"ekf_only_{state}"] = self.classify(
                f"ekf_only_{state}", karnet=None, input=ClassifierInput.EKF, state=state
            )
        notify(f"seed {self.seed}: baseline autoencoder latent alone")
        results["baselines"]["latent_only"] = self.classify(
            "latent_only", karnet=None, ae=ae, input=ClassifierInput.LATENT
        )
        results["baselines"]["majority_class"] = {m: self.majority[m] for m in METRICS}
        return results


def aggregate(per_seed: list[dict[str, Any]]) -> dict[str, Any]:
    """{metric}_mean / _std / _per_seed over the seeds' dicts of numbers (others are left out)."""
    out: dict[str, Any] = {}
    for key, first in per_seed[0].items():
        if isinstance(first, (int, float)) and not isinstance(first, bool):
            values = [float(s[key]) for s in per_seed]
            out[f"{key}_per_seed"] = values
            out[f"{key}_mean"] = float(np.mean(values))
            out[f"{key}_std"] = float(np.std(values, ddof=1)) if len(values) > 1 else 0.0
    if "confusion_matrix" in per_seed[0]:
        out["confusion_matrix_sum"] = np.sum([s["confusion_matrix"] for s in per_seed], axis=0).tolist()
    return out


def _comparison(seeds: list[_Seed], config: ExperimentConfig) -> dict[str, Any]:
    """Paired differences with intervals and the order sentence, per state form."""
    true = np.asarray(seeds[0].true, dtype=np.int64)
    out: dict[str, Any] = {}
    for state in config.states:
        names = {"none": "none", "late": f"late-{state}", "early": f"early-{state}"}
        predictions = {
            mode: np.asarray([s.predictions[name] for s in seeds], dtype=np.int64)
            for mode, name in names.items()
        }
        predictions["ekf_only"] = np.asarray(
            [s.predictions[f"ekf_only_{state}"] for s in seeds], dtype=np.int64
        )
        pairs = (*PAIRS, ("late", "ekf_only"), ("early", "ekf_only"))
        differences = paired_differences(
            true, predictions, pairs, resamples=config.bootstrap, block=config.bootstrap_block
        )
        out[str(state)] = {"differences": differences, **order_sentence(str(state), differences)}
    return out


def run_experiment(
    config: ExperimentConfig,
    data: Path,
    out: Path,
    *,
    runtime: Runtime,
    notify: Notify | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Train and score every model of every seed on the dataset `data` into OUT/runs; results.json's data."""
    say = notify or log.info
    bars = progress or (lambda _: None)
    ds = open_dataset(data)  # a DatasetError names the folder before any training starts
    seeds, per_seed = [], []
    for seed in range(config.seeds):
        runs = out / "runs" / f"seed-{seed}"
        shutil.rmtree(runs, ignore_errors=True)  # a rerun trains afresh: same arguments, same numbers
        seeds.append(_Seed(seed, config, data, runs, runtime, bars))
        per_seed.append(seeds[-1].run(say))
    default = str(config.states[0])
    by_state = {
        state: {
            mode: aggregate([s["fusion_by_state"][state][mode] for s in per_seed])
            for mode in map(str, FUSIONS)
        }
        for state in map(str, config.states)
    }
    baselines = {
        name: aggregate([s["baselines"][name] for s in per_seed]) for name in per_seed[0]["baselines"]
    }
    autoencoder = aggregate([s["autoencoder"] for s in per_seed])
    comparison = _comparison(seeds, config)
    karnets = [m for state in by_state.values() for m in state.values()]
    return {
        "seeds": config.seeds,
        "experiment": to_dict(config),
        "device": runtime.device,
        "dataset": {**ds.summary(), "recipe": ds.provenance},
        "versions": {"torch": torch.__version__, **ds.provenance["versions"]},
        "default_state": default,
        "fusion": by_state[default],
        "fusion_by_state": by_state,
        "baselines": baselines,
        "autoencoder": autoencoder | {"mean_frame_msssim": autoencoder["mean_frame_msssim_mean"]},
        "copy_last_msssim": float(np.mean([m["copy_last_msssim_mean"] for m in karnets])),
        "mean_frame_msssim": float(np.mean([m["mean_frame_msssim_mean"] for m in karnets])),
        "comparison": comparison,
        "conclusion": {
            "state": default,
            **{k: comparison[default][k] for k in ("order_early_late_none_held", "sentence")},
        },
        "per_seed": per_seed,
    }
