"""The paper's sim-to-real table: KARNet on real drives, trained from scratch or fine-tuned from the sim.

`karnet reproduce --data D [--pretrain-data S]`. The paper pretrains on simulated front-camera images and
fine-tunes on the Udacity drives (without IMU & GNSS 45.92 ± 1.66 % accuracy, with them 77.24 ± 1.24 %).
Here, on any ingested dataset D:

- once, on the simulated dataset S: the autoencoder, then KARNet with no state (`images`) and with the
  EKF state fused (`images_state`, `TransferConfig.fusion`); the sim model a user would carry over;
- per seed, on D: `scratch`, the autoencoder and both KARNets trained on D alone; and `pretrained`, the
  autoencoder fine-tuned from S's (`--init`), each KARNet's GRU fine-tuned from S's on that autoencoder;
  a classifier (trained on D) on each frozen KARNet, scored on D's test split;
- beside them the easy answers of the simulated report: the majority class, the previous action, the
  learning-free state rule, and classifiers on the EKF state alone and on the latent of the autoencoder
  trained on D alone.

Windows, horizons and bootstrap blocks are seconds, made frames at each dataset's own camera rate, so a
10 Hz dashcam drive gets the same spans of time as 20 Hz simulator data. The seed varies the runs on D
(initialisation and data order), never the data or the pretrained model.
"""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch

from karnet_data.config import to_dict
from karnet_data.errors import ConfigError
from karnet_data.format.dataset import Dataset, open_dataset
from karnet_models.classifier import ClassifierInput
from karnet_models.evaluate import evaluate_classifier
from karnet_models.experiment.closed_loop.episodes import train_seeds
from karnet_models.experiment.profiles import TransferConfig
from karnet_models.experiment.reproduce import METRICS, Notify, Progress, aggregate
from karnet_models.experiment.stats import paired_differences
from karnet_models.karnet import Fusion
from karnet_models.training.config import InitRef, TrainConfig
from karnet_models.training.stages import Runtime, train_autoencoder, train_classifier, train_karnet
from karnet_models.windows import span_frames

INITS = ("scratch", "pretrained")
INPUTS = ("images", "images_state")
PAPER_ACCURACY = {"images": (45.92, 1.66), "images_state": (77.24, 1.24)}  # % fine-tuned on Udacity
# the differences each report states: what pretraining adds, and what the state adds
PAIRS = (
    ("pretrained/images", "scratch/images"),
    ("pretrained/images_state", "scratch/images_state"),
    ("scratch/images_state", "scratch/images"),
    ("pretrained/images_state", "pretrained/images"),
)
EASY = ("previous_action", "state_rule")
LEARNT = ("ekf_only", "latent_only")  # the parts alone: the EKF state, the real data's autoencoder latent


def karnet_windows(config: TransferConfig, base: TrainConfig, dataset: Dataset) -> TrainConfig:
    """`base` with the window and horizon of `config` in frames at the dataset's camera rate."""
    fps = _fps(dataset)
    window = span_frames(config.window_s, fps, least=2)
    return dataclasses.replace(
        base, window=window, horizon=min(span_frames(config.horizon_s, fps), window - 1)
    )


def refuse_overlap(real: Dataset, sim: Dataset) -> None:
    """A ConfigError where the sim data could hold the real data's test frames: the same dataset, the
    same recipe, or simulated episodes of the same seeds."""
    shared = set(train_seeds(real)) & set(train_seeds(sim))
    if real.version_id == sim.version_id or real.recipe_id == sim.recipe_id or shared:
        what = f"{len(shared)} episode seed(s) of the same simulator" if shared else "the same data"
        raise ConfigError(
            f"--pretrain-data {sim.where} and --data {real.where} hold {what}: pretraining would see the "
            "test frames; pretrain on another recipe (another --seed)"
        )


def _fps(dataset: Dataset) -> float:
    if not dataset.info.fps > 0:
        raise ConfigError(
            f"{dataset.where}: meta/info.json gives no camera rate; rebuild it with this karnet"
        )
    return float(dataset.info.fps)


class _Runs:
    """The runs of the experiment in OUT/runs: pretrain/ once, seed-N/<init>-<input> per seed."""

    def __init__(
        self,
        config: TransferConfig,
        data: Path,
        pretrain: Path,
        out: Path,
        runtime: Runtime,
        progress: Progress,
    ) -> None:
        self.config, self.data, self.pretrain, self.runs = config, data, pretrain, out / "runs"
        self.runtime, self.progress = runtime, progress
        self.real, self.sim = open_dataset(data), open_dataset(pretrain)
        refuse_overlap(self.real, self.sim)

    def _fusion(self, input_: str) -> Fusion:
        return Fusion.NONE if input_ == "images" else self.config.fusion

    def pretrained(self, notify: Notify) -> dict[str, Path]:
        """The sim models: the autoencoder and a KARNet per input, trained on S (seed 0)."""
        runs = self.runs / "pretrain"
        shutil.rmtree(runs, ignore_errors=True)  # a rerun trains afresh: same arguments, same numbers
        notify(f"pretraining on {self.pretrain}: autoencoder")
        train_autoencoder(
            self.pretrain, runs / "ae", train=self.config.pretrain_ae, model=self.config.autoencoder,
            runtime=self.runtime, on_progress=self.progress("pretrain ae"),
        )  # fmt: skip
        out = {"ae": runs / "ae"}
        for input_ in INPUTS:
            notify(f"pretraining on {self.pretrain}: KARNet {input_}")
            out[input_] = runs / f"karnet-{input_}"
            train_karnet(
                self.pretrain, out[input_], ae=runs / "ae", fusion=self._fusion(input_), state=self.config.state,
                train=karnet_windows(self.config, self.config.pretrain_karnet, self.sim),
                runtime=self.runtime, on_progress=self.progress(f"pretrain karnet {input_}"),
            )  # fmt: skip
        return out

    def seed(self, seed: int, sim: dict[str, Path], notify: Notify) -> dict[str, dict[str, Any]]:
        """Per init and input: the test report of the classifier on that KARNet, trained on D."""
        runs = self.runs / f"seed-{seed}"
        shutil.rmtree(runs, ignore_errors=True)  # a rerun trains afresh: same arguments, same numbers
        reports: dict[str, dict[str, Any]] = {}
        for init in INITS:
            notify(f"seed {seed}: autoencoder on {self.data} ({init})")
            ae = runs / f"ae-{init}"
            train_autoencoder(
                self.data, ae, train=dataclasses.replace(self.config.ae, seed=seed), model=self.config.autoencoder,
                runtime=self.runtime, on_progress=self.progress(f"seed {seed} ae {init}"),
                init=self._ref(sim["ae"]) if init == "pretrained" else None,
            )  # fmt: skip
            for input_ in INPUTS:
                name = f"{init}-{input_}"
                notify(f"seed {seed}: KARNet {name}, then its classifier")
                karnet = runs / f"karnet-{name}"
                train_karnet(
                    self.data, karnet, ae=ae, fusion=self._fusion(input_), state=self.config.state,
                    train=dataclasses.replace(karnet_windows(self.config, self.config.karnet, self.real), seed=seed),
                    runtime=self.runtime, on_progress=self.progress(f"seed {seed} karnet {name}"),
                    init=self._ref(sim[input_]) if init == "pretrained" else None,
                )  # fmt: skip
                reports[f"{init}/{input_}"] = self._classify(
                    runs / f"classifier-{name}", seed, karnet=karnet, input=ClassifierInput.KARNET
                )
        notify(f"seed {seed}: baselines the EKF state alone and the autoencoder latent alone")
        reports["latent_only"] = self._classify(
            runs / "classifier-latent_only",
            seed,
            karnet=None,
            ae=runs / "ae-scratch",
            input=ClassifierInput.LATENT,
        )
        reports["ekf_only"] = self._classify(
            runs / "classifier-ekf_only",
            seed,
            karnet=None,
            input=ClassifierInput.EKF,
            state=self.config.state,
        )
        return reports

    def _ref(self, run: Path) -> InitRef:
        return InitRef(run=str(run), version_id=self.sim.version_id)

    def _classify(self, run: Path, seed: int, **options: Any) -> dict[str, Any]:
        window = span_frames(self.config.classifier_window_s, _fps(self.real))
        train = dataclasses.replace(self.config.classifier, seed=seed, window=window)
        train_classifier(
            self.data, run, train=train, class_weights=self.config.class_weights, runtime=self.runtime,
            on_progress=self.progress(f"seed {seed} {run.name}"), **options,
        )  # fmt: skip
        return evaluate_classifier(run, self.data, split="test", batch_size=self.config.eval_batch_size,
                                   runtime=self.runtime)  # fmt: skip


def _scores(report: dict[str, Any]) -> dict[str, Any]:
    return {m: report[m] for m in METRICS} | {"confusion_matrix": report["confusion_matrix"]}


def run_transfer(
    config: TransferConfig,
    data: Path,
    pretrain: Path,
    out: Path,
    *,
    runtime: Runtime,
    notify: Notify,
    progress: Progress,
) -> dict[str, Any]:
    """Train and score the table on `data` (real) with `pretrain` (sim) into OUT/runs; results.json's data."""
    runs = _Runs(config, data, pretrain, out, runtime, progress)
    sim = runs.pretrained(notify)
    per_seed = [runs.seed(seed, sim, notify) for seed in range(config.seeds)]
    first = per_seed[0]
    table = {
        init: {input_: aggregate([_scores(s[f"{init}/{input_}"]) for s in per_seed]) for input_ in INPUTS}
        for init in INITS
    }
    baselines = {
        "majority_class": aggregate([s["ekf_only"]["majority_class"] for s in per_seed]),
        **{n: aggregate([s["ekf_only"]["baselines"][n] for s in per_seed]) for n in EASY},
        **{n: aggregate([_scores(s[n]) for s in per_seed]) for n in LEARNT},
    }
    return {
        "seeds": config.seeds,
        "experiment": to_dict(config),
        "device": runtime.device,
        "dataset": {**runs.real.summary(), "recipe": runs.real.provenance},
        "pretrain_dataset": {**runs.sim.summary(), "recipe": runs.sim.provenance},
        "windows": _windows(config, runs),
        "versions": {"torch": torch.__version__, **(runs.real.provenance.get("versions") or {})},
        "test_windows": len(first["ekf_only"]["true"]),
        "transfer": table,
        "baselines": baselines,
        "comparison": _comparison(per_seed, config, _fps(runs.real)),
        "paper_accuracy": {k: {"mean": m, "std": s} for k, (m, s) in PAPER_ACCURACY.items()},
    }


def _windows(config: TransferConfig, runs: _Runs) -> dict[str, Any]:
    """The frames each span of time became, per dataset."""
    out = {}
    for name, dataset in (("data", runs.real), ("pretrain_data", runs.sim)):
        train = karnet_windows(config, config.karnet, dataset)
        out[name] = {"fps": _fps(dataset), "karnet_window": train.window, "karnet_horizon": train.horizon}
    out["data"]["classifier_window"] = span_frames(config.classifier_window_s, _fps(runs.real))
    return out


def _comparison(per_seed: list[dict[str, Any]], config: TransferConfig, fps: float) -> dict[str, Any]:
    """Paired differences of test balanced accuracy with 95 % intervals: pretraining against scratch per
    input, the state against images per init, and each cell against the learning-free answers."""
    true = np.asarray(per_seed[0]["ekf_only"]["true"], dtype=np.int64)
    for seed, reports in enumerate(per_seed):  # pairs only where every model saw the same windows
        for name, report in reports.items():
            if not np.array_equal(np.asarray(report["true"], dtype=np.int64), true):
                raise RuntimeError(f"seed {seed} {name}: scored on other test windows than the rest")
    predictions = {
        name: np.asarray([s[name]["predicted"] for s in per_seed], dtype=np.int64)
        for name in [f"{i}/{n}" for i in INITS for n in INPUTS] + list(LEARNT)
    }
    for easy in EASY:
        predictions[easy] = np.asarray([s["ekf_only"]["baselines"][easy]["predicted"] for s in per_seed])
    cells = [f"{i}/{n}" for i in INITS for n in INPUTS]
    pairs = (*PAIRS, *((c, e) for c in cells for e in (*EASY, *LEARNT)))
    return paired_differences(
        true, predictions, pairs, resamples=config.bootstrap, block=span_frames(config.bootstrap_block_s, fps)
    )
