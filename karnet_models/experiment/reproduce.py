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
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch

from karnet_data.config import to_dict
from karnet_data.format.dataset import Dataset, open_dataset
from karnet_models.autoencoder import Autoencoder
from karnet_models.classifier import ClassifierInput
from karnet_models.errors import WindowError
from karnet_models.evaluate import evaluate_classifier
from karnet_models.experiment.jobs import Job, run_jobs
from karnet_models.experiment.profiles import PAPER, QUICK, STANDARD, ExperimentConfig
from karnet_models.experiment.stats import (
    PAIRS,
    order_sentence,
    paired_differences,
    paired_score_differences,
    parts_sentence,
    verdict,
)
from karnet_models.karnet import Fusion, KARNet, KARNetConfig, Predict
from karnet_models.quality import autoencoder_quality, karnet_quality, mean_train_frame
from karnet_models.training.config import BEST_CHECKPOINT, Stage, TrainConfig
from karnet_models.training.loop import ProgressFn, resolve_device
from karnet_models.training.run_folder import load_checkpoint, load_weights, read_run_config
from karnet_models.training.stages import Runtime, train_autoencoder, train_classifier, train_karnet
from karnet_models.training.waypoints import train_waypoints, window_errors
from karnet_models.windows import FrameIndex, Normaliser, StateForm, WindowDataset
from karnet_models.world_model import DETAIL_FIT_SPLIT, WindowScores, horizon_scores, horizon_strip

__all__ = ["PAPER", "QUICK", "STANDARD", "ExperimentConfig", "run_experiment"]

log = logging.getLogger(__name__)

FUSIONS = (Fusion.NONE, Fusion.LATE, Fusion.EARLY)
STATE_ONLY = "ekf_only"  # the states-alone runs and baselines, per state form: `ekf_only_<state>`
METRICS = ("balanced_accuracy", "macro_f1", "accuracy")  # the headline first

Notify = Callable[[str], None]
Progress = Callable[[str], ProgressFn | None]


def with_seed(config: TrainConfig, seed: int) -> TrainConfig:
    return dataclasses.replace(config, seed=seed)


def _scores(report: dict[str, Any]) -> dict[str, Any]:
    return {m: report[m] for m in METRICS} | {"confusion_matrix": report["confusion_matrix"]}


WORLD_PICTURE = "world-model.png"


def world_name(fusion: Fusion, state: StateForm, predict: Predict = Predict.CHANGE) -> str:
    """A KARNet's name in the runs and the world-model results: `none`, `late-ego`, `none-absolute`..."""
    name = str(fusion) if fusion is Fusion.NONE else f"{fusion}-{state}"
    return name if predict is Predict.CHANGE else f"{name}-{predict}"


def horizon_key(ahead_s: float) -> str:
    """How results.json names a label horizon: "0.5" (seconds)."""
    return f"{ahead_s:g}"


@dataclass(frozen=True)
class _Stages:
    """The stages of one seed, each training one run in OUT/runs/seed-N/<run> and scoring it on the
    test split. They are `jobs` (run in worker processes): each returns plain data, and takes the
    runs it builds on by their folders."""

    seed: int
    config: ExperimentConfig
    data: Path
    runs: Path
    runtime: Runtime
    mean_frame: torch.Tensor  # the mean train frame, the MS-SSIM floor

    def _train(self, config: TrainConfig) -> TrainConfig:
        return with_seed(config, self.seed)

    def autoencoder(self, on_progress: ProgressFn | None) -> dict[str, float]:
        train_autoencoder(
            self.data, self.runs / "ae", train=self._train(self.config.ae), model=self.config.autoencoder,
            runtime=self.runtime, on_progress=on_progress,
        )  # fmt: skip
        quality = autoencoder_quality(
            self.ae_model(), self.data, "test", max_frames=self.config.quality_windows, mean_frame=self.mean_frame
        )  # fmt: skip
        return {
            "msssim": float(quality["msssim_mean"]),
            "mean_frame_msssim": float(quality["mean_frame_msssim"]),
        }

    def ae_model(self) -> Autoencoder:
        """The pre-trained autoencoder (best.pt): the baselines' decoder."""
        model = Autoencoder(self.config.autoencoder)
        load_weights(model, load_checkpoint(self.runs / "ae", BEST_CHECKPOINT), self.runs / "ae")
        return model.to(resolve_device(self.runtime.device))

    def karnet(
        self, fusion: Fusion, state: StateForm, predict: Predict, on_progress: ProgressFn | None
    ) -> _World:
        name = world_name(fusion, state, predict)
        run = self.runs / f"karnet-{name}"
        train_karnet(
            self.data, run, ae=self.runs / "ae", fusion=fusion, state=state, predict=predict,
            train=self._train(self.config.karnet), runtime=self.runtime, on_progress=on_progress,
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
        return _World(
            {("msssim" if k == "msssim_mean" else k): float(quality[k]) for k in keys},
            *self._world_model(model, config.data.normaliser, run),
        )

    def _world_model(
        self, model: KARNet, normaliser: Normaliser, run: Path
    ) -> tuple[WindowScores, tuple[float, ...] | None]:
        """The KARNet rolled open loop at the horizons, and its detail weights fitted on validation (None:
        no validation window long enough); its pictures drawn for seed 0."""
        dataset = open_dataset(self.data)
        fill = float(self.mean_frame.mean())
        autoencoder = self.ae_model()

        def scores_on(split: str, windows: int | None, baselines: bool = True) -> WindowScores:
            return horizon_scores(
                model, dataset, split, normaliser=normaliser, autoencoder=autoencoder,
                horizons=self.config.horizons, max_windows=windows, fill=fill, baselines=baselines,
            )  # fmt: skip

        scores = scores_on("test", self.config.world_model_windows)
        try:  # the weights from the model's series alone, on at most DETAIL_FIT_WINDOWS windows
            fit = _at_most(self.config.world_model_windows, DETAIL_FIT_WINDOWS)
            detail = scores_on(DETAIL_FIT_SPLIT, fit, baselines=False).detail_weights()
        except WindowError:  # reported without the detail readout, not failed
            detail = None
        if self.seed == 0:
            horizon_strip(
                model, dataset, run / WORLD_PICTURE, normaliser=normaliser, horizons=self.config.horizons
            )
        return scores, detail

    def classify(
        self, name: str, ahead_s: float, options: dict[str, Any], on_progress: ProgressFn | None
    ) -> dict[str, Any]:
        """Train classifier-<name> (for the action `ahead_s` later) and score it on the test split: its
        scores, its per-window predictions, the true classes and evaluate's baselines."""
        run = self.runs / classifier_run(name, ahead_s)
        train_classifier(
            self.data, run, train=self._train(self.config.classifier), class_weights=self.config.class_weights,
            label_ahead_s=ahead_s, runtime=self.runtime, on_progress=on_progress, **options,
        )  # fmt: skip
        report = evaluate_classifier(
            run, self.data, split="test", batch_size=self.config.eval_batch_size, runtime=self.runtime
        )
        return {"scores": _scores(report)} | {
            k: report[k] for k in ("predicted", "true", "majority_class", "baselines")
        }

    def waypoint_head(
        self, name: str, source: dict[str, Any], on_progress: ProgressFn | None
    ) -> tuple[dict[str, float], np.ndarray]:
        """The waypoint network on `source`: {val_l1, test_l1} and the test split's per-window L1."""
        assert self.config.waypoints is not None
        run = self.runs / f"waypoints-{name}"
        fit = train_waypoints(
            self.data, run, train=self._train(self.config.waypoints), device=self.runtime.device,
            on_progress=on_progress, **source,
        )  # fmt: skip
        errors = window_errors(run, self.data, "test")  # checked non-empty at the start
        return {"val_l1": float(fit.best_loss), "test_l1": float(errors.mean())}, errors


@dataclass(frozen=True)
class _World:
    """A KARNet's stage: its test quality, its open-loop scores at the horizons, its detail weights."""

    quality: dict[str, float]
    scores: WindowScores
    detail: tuple[float, ...] | None


def classifier_run(name: str, ahead_s: float) -> str:
    return f"classifier-{name}" if ahead_s == 0 else f"classifier-{name}-ahead{horizon_key(ahead_s)}s"


class _Seed:
    """The runs of one seed: its stages as jobs (`jobs`), then their results read in one order (`collect`)."""

    def __init__(self, stages: _Stages) -> None:
        self.stages, self.seed, self.config = stages, stages.seed, stages.config
        # per label horizon: each model's test predictions, the true classes, the majority-class row
        self.predictions: dict[str, dict[str, list[int]]] = {}
        self.true: dict[str, list[int]] = {}
        self.majority: dict[str, dict[str, Any]] = {}
        self.learning_free: dict[str, dict[str, Any]] = {}  # evaluate's baselines of each horizon
        self.world: dict[str, WindowScores] = {}  # each KARNet's open-loop scores at the horizons
        # each KARNet's detail weights, fitted on validation (None: no validation window long enough)
        self.detail: dict[str, tuple[float, ...] | None] = {}
        self.waypoint_errors: dict[str, np.ndarray] = {}  # each waypoint head's test L1 per window

    def key(self, run: str) -> str:
        return f"seed-{self.seed}/{run}"

    def karnets(self) -> list[tuple[Fusion, StateForm, Predict]]:
        """KARNet per state form and fusion mode (images only once: it reads no state), then the paper's
        absolute prediction (images only) where compared."""
        states = self.config.states
        out = [
            (f, s, Predict.CHANGE) for s in states for f in FUSIONS if f is not Fusion.NONE or s == states[0]
        ]
        return out + ([(Fusion.NONE, states[0], Predict.ABSOLUTE)] if self.config.compare_absolute else [])

    def classifiers(self) -> list[tuple[str, dict[str, Any], str]]:
        """(name, training options, what is told) of each classifier of a label horizon, in the results' order."""
        out: list[tuple[str, dict[str, Any], str]] = []
        for state in self.config.states:
            for fusion in FUSIONS:
                if fusion is Fusion.NONE and state != self.config.states[0]:
                    continue  # reads no state: the first form's
                name = world_name(fusion, state)
                karnet = {"karnet": self.stages.runs / f"karnet-{name}", "input": ClassifierInput.KARNET}
                out.append((name, karnet, f"classifier on KARNet {name}"))
            ekf = {"karnet": None, "input": ClassifierInput.EKF, "state": state}
            out.append((f"{STATE_ONLY}_{state}", ekf, f"baseline EKF states alone ({state})"))
        latent = {"karnet": None, "ae": self.stages.runs / "ae", "input": ClassifierInput.LATENT}
        return [*out, ("latent_only", latent, "baseline autoencoder latent alone")]

    def waypoint_heads(self) -> list[tuple[str, dict[str, Any], tuple[str, ...]]]:
        """(name, source, the runs it needs) of the waypoint network on the window's states alone (per
        form) and on every KARNet, a fused head's state branch starting as the states-alone run."""
        out: list[tuple[str, dict[str, Any], tuple[str, ...]]] = []
        for state in self.config.states:
            alone = f"{STATE_ONLY}_{state}"
            out.append((alone, {"karnet": None, "state": state}, ()))
            for fusion in FUSIONS:
                name = world_name(fusion, state)
                if fusion is Fusion.NONE and state != self.config.states[0]:
                    continue  # images only: one run for every form
                fused = fusion is not Fusion.NONE
                source = {"karnet": self.stages.runs / f"karnet-{name}", "states": None}
                if fused:
                    source["states"] = self.stages.runs / f"waypoints-{alone}"
                needs = (f"karnet-{name}",) + ((f"waypoints-{alone}",) if fused else ())
                out.append((name, source, needs))
        return out

    def jobs(self) -> list[Job]:
        """Every stage of the seed; those that need nothing first (the autoencoder, the states-alone heads)."""
        s, seed = self.stages, self.seed
        ae = self.key("ae")
        jobs = [Job(ae, f"seed {seed} ae", s.autoencoder, say=f"seed {seed}: autoencoder")]
        for name, options, said in self.classifiers():
            if options["input"] is ClassifierInput.EKF:
                jobs += self._classifier_jobs(name, options, said, needs=())
        if self.config.waypoints is not None:
            for name, source, needs in self.waypoint_heads():
                if not needs:
                    jobs.append(self._waypoint_job(name, source, needs))
        for fusion, state, predict in self.karnets():
            name = world_name(fusion, state, predict)
            said = (
                f"KARNet fusion none, the paper's {predict} prediction"
                if predict is not Predict.CHANGE
                else f"KARNet fusion {fusion} ({state} state)"
            )
            work = partial(s.karnet, fusion, state, predict)
            jobs.append(
                Job(
                    self.key(f"karnet-{name}"),
                    f"seed {seed} karnet {name}",
                    work,
                    (ae,),
                    f"seed {seed}: {said}",
                )
            )
        for name, options, said in self.classifiers():
            if options["input"] is not ClassifierInput.EKF:
                needs = (f"karnet-{name}",) if options["input"] is ClassifierInput.KARNET else ("ae",)
                jobs += self._classifier_jobs(name, options, said, needs)
        if self.config.waypoints is not None:
            jobs += [self._waypoint_job(*head) for head in self.waypoint_heads() if head[2]]
        return jobs

    def _classifier_jobs(
        self, name: str, options: dict[str, Any], said: str, needs: tuple[str, ...]
    ) -> list[Job]:
        jobs = []
        for ahead in self.config.label_ahead_s:
            key = horizon_key(ahead)
            when = f" (the action {key} s ahead)" if ahead else ""
            label = f"seed {self.seed} classifier {name}" + (f" +{key} s" if ahead else "")
            work = partial(self.stages.classify, name, ahead, options)
            needs_keys = tuple(self.key(n) for n in needs)
            jobs.append(
                Job(
                    self.key(classifier_run(name, ahead)),
                    label,
                    work,
                    needs_keys,
                    f"seed {self.seed}: {said}{when}",
                )
            )
        return jobs

    def _waypoint_job(self, name: str, source: dict[str, Any], needs: tuple[str, ...]) -> Job:
        said = (
            f"waypoints on the EKF states alone ({source['state']})"
            if not needs
            else f"waypoints on KARNet {name}"
        )
        work = partial(self.stages.waypoint_head, name, source)
        return Job(
            self.key(f"waypoints-{name}"), f"seed {self.seed} waypoints {name}", work,
            tuple(self.key(n) for n in needs), f"seed {self.seed}: {said}",
        )  # fmt: skip

    def collect(self, done: dict[str, Any]) -> dict[str, Any]:
        """The seed's results from its jobs': test scores per label horizon, state form and fusion mode,
        per baseline; the world models at the horizons; the waypoint heads."""
        quality: dict[tuple[str, str], dict[str, float]] = {}
        for fusion, state, predict in self.karnets():
            name = world_name(fusion, state, predict)
            world: _World = done[self.key(f"karnet-{name}")]
            self.world[name], self.detail[name] = world.scores, world.detail
            if predict is Predict.CHANGE:
                quality[(str(state), str(fusion))] = world.quality
        horizons = {horizon_key(a): self._classifiers(done, quality, a) for a in self.config.label_ahead_s}
        first = horizons[horizon_key(self.config.label_ahead_s[0])]
        world_summary = {name: scores.summary(self.detail[name]) for name, scores in self.world.items()}
        waypoints = {}
        if self.config.waypoints is not None:
            for name, _, _ in self.waypoint_heads():
                waypoints[name], self.waypoint_errors[name] = done[self.key(f"waypoints-{name}")]
        return {
            **first, "autoencoder": done[self.key("ae")], "label_ahead": horizons, "world_model": world_summary,
            "waypoints": waypoints,
        }  # fmt: skip

    def _classifiers(
        self, done: dict[str, Any], quality: dict[tuple[str, str], dict[str, float]], ahead: float
    ) -> dict[str, Any]:
        """The classifier of every KARNet and the baselines, for the action `ahead` seconds later."""
        key = horizon_key(ahead)
        results: dict[str, Any] = {"fusion_by_state": {}, "baselines": {}}
        for name, options, _ in self.classifiers():
            report = done[self.key(classifier_run(name, ahead))]
            self.predictions.setdefault(key, {})[name] = report["predicted"]
            self.true[key], self.majority[key] = report["true"], report["majority_class"]
            self.learning_free[key] = report["baselines"]
            if options["input"] is ClassifierInput.KARNET:
                fusion, _, state = name.partition("-")
                state = state or str(self.config.states[0])
                results["fusion_by_state"].setdefault(state, {})[fusion] = (
                    report["scores"] | quality[(state, fusion)]
                )
            else:
                results["baselines"][name] = report["scores"]
        for state in map(str, self.config.states[1:]):  # images only reads no state: the first form's
            none = results["fusion_by_state"][str(self.config.states[0])][str(Fusion.NONE)]
            results["fusion_by_state"][state] = {str(Fusion.NONE): none, **results["fusion_by_state"][state]}
        results["baselines"]["majority_class"] = {m: self.majority[key][m] for m in METRICS}
        for name, scores in self.learning_free[key].items():  # previous_action, state_rule
            results["baselines"][name] = {m: scores[m] for m in METRICS}
            self.predictions[key][name] = scores["predicted"]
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


LEARNING_FREE = ("previous_action", "state_rule")  # the easy answers every model is paired against


def _comparison(seeds: list[_Seed], config: ExperimentConfig, key: str) -> dict[str, Any]:
    """Paired differences with intervals and the order sentence, per state form, for one label horizon:
    the modes against each other, against the EKF state alone, and against the learning-free answers."""
    true = np.asarray(seeds[0].true[key], dtype=np.int64)
    out: dict[str, Any] = {}
    for state in config.states:
        names = {
            "none": "none",
            "late": f"late-{state}",
            "early": f"early-{state}",
            "ekf_only": f"ekf_only_{state}",
            **{name: name for name in LEARNING_FREE},
        }
        predictions = {
            short: np.asarray([s.predictions[key][name] for s in seeds], dtype=np.int64)
            for short, name in names.items()
        }
        gains = [(mode, easy) for mode in ("none", "late", "early") for easy in LEARNING_FREE]
        pairs = (*PAIRS, ("late", "ekf_only"), ("early", "ekf_only"), *gains)
        differences = paired_differences(
            true, predictions, pairs, resamples=config.bootstrap, block=config.bootstrap_block
        )
        parts = parts_sentence(str(state), differences)
        out[str(state)] = {
            "differences": differences,
            **order_sentence(str(state), differences),
            "parts": parts,
        }
    return out


def _horizon(
    per_seed: list[dict[str, Any]], seeds: list[_Seed], config: ExperimentConfig, key: str
) -> dict[str, Any]:
    """Scores over seeds of one label horizon: per state form and mode, per baseline, and the pairs."""
    by_state = {
        state: {
            mode: aggregate([s["label_ahead"][key]["fusion_by_state"][state][mode] for s in per_seed])
            for mode in map(str, FUSIONS)
        }
        for state in map(str, config.states)
    }
    names = per_seed[0]["label_ahead"][key]["baselines"]
    baselines = {n: aggregate([s["label_ahead"][key]["baselines"][n] for s in per_seed]) for n in names}
    return {
        "label_ahead_s": float(key),
        "test_windows": len(seeds[0].true[key]),
        "fusion_by_state": by_state,
        "baselines": baselines,
        "comparison": _comparison(seeds, config, key),
    }


def run_experiment(
    config: ExperimentConfig,
    data: Path,
    out: Path,
    *,
    runtime: Runtime,
    notify: Notify | None = None,
    progress: Progress | None = None,
    workers: int = 1,
) -> dict[str, Any]:
    """Train and score every model of every seed on the dataset `data` into OUT/runs, the stages on up to
    `workers` processes (`jobs`: the same results for any count); results.json's data.

    The top-level scores are those of the first label horizon (0 s: the paper's task); every horizon's
    are under `label_ahead.<seconds>`."""
    say = notify or log.info
    bars = progress or (lambda _: None)
    ds = open_dataset(data)  # a DatasetError names the folder before any training starts
    if config.waypoints is not None:
        _require_waypoint_windows(ds, config.waypoints.window)
    mean_frame = mean_train_frame(data, config.autoencoder.image_size)
    seeds = []
    for seed in range(config.seeds):
        runs = out / "runs" / f"seed-{seed}"
        shutil.rmtree(runs, ignore_errors=True)  # a rerun trains afresh: same arguments, same numbers
        seeds.append(_Seed(_Stages(seed, config, data, runs, runtime, mean_frame)))
    done = run_jobs([job for s in seeds for job in s.jobs()], workers, say, bars, preload=(__name__,))
    per_seed = [s.collect(done) for s in seeds]
    default = str(config.states[0])
    horizons = {
        horizon_key(a): _horizon(per_seed, seeds, config, horizon_key(a)) for a in config.label_ahead_s
    }
    first = horizons[horizon_key(config.label_ahead_s[0])]
    by_state, comparison = first["fusion_by_state"], first["comparison"]
    world = world_model_results(seeds, config)
    waypoints = waypoint_results(per_seed, seeds, config) if config.waypoints is not None else {}
    autoencoder = aggregate([s["autoencoder"] for s in per_seed])
    karnets = [m for state in by_state.values() for m in state.values()]
    return {
        "seeds": config.seeds,
        "experiment": to_dict(config),
        "device": runtime.device,
        "dataset": {**ds.summary(), "recipe": ds.provenance},
        "versions": {"torch": torch.__version__, **ds.provenance["versions"]},
        "default_state": default,
        "label_ahead_s": first["label_ahead_s"],
        "fusion": by_state[default],
        "fusion_by_state": by_state,
        "baselines": first["baselines"],
        "label_ahead": horizons,
        "world_model": world,
        "waypoints": waypoints,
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


def _require_waypoint_windows(ds: Dataset, window: int) -> None:
    """Test windows with driving targets, checked before any seed trains (the waypoint heads come last)."""
    normaliser = Normaliser.from_dataset(ds)
    index = FrameIndex(ds, normaliser.state, targets=True)  # names the shard that lacks the columns
    windows = WindowDataset(
        ds, "test", window=window, normaliser=normaliser, images=False, index=index, targets=True
    )
    if not len(windows):
        raise WindowError(
            f"{ds.where} (test): no window with driving targets to score the waypoint heads on; build "
            "longer episodes or leave the waypoints out of the profile (waypoints=None)"
        )


def waypoint_results(
    per_seed: list[dict[str, Any]], seeds: list[_Seed], config: ExperimentConfig
) -> dict[str, Any]:
    """The waypoint heads over seeds: {state: {name: val_l1 / test_l1 mean, std, per seed}}, and per state
    form each fused head against its parts (the states alone, the images alone) on the test windows,
    paired, with 95 % intervals: a head is worse than a part only where the whole interval lies above 0
    (L1: lower is better)."""
    names = list(per_seed[0]["waypoints"])
    errors = {n: np.stack([s.waypoint_errors[n] for s in seeds]) for n in names}  # (S, W)
    out: dict[str, Any] = {"test_windows": int(errors[names[0]].shape[1])}
    for state in map(str, config.states):
        parts = ("none", f"{STATE_ONLY}_{state}")
        fused = [n for n in names if n.endswith(f"-{state}")]  # late-<state>, early-<state>
        pairs = [(f, p) for f in fused for p in parts]
        differences = paired_score_differences(
            errors, pairs, resamples=config.bootstrap, block=config.bootstrap_block
        )  # consecutive windows
        worse = {f: [p for p in parts if verdict(differences[f"{f} vs {p}"]) == ">"] for f in fused}
        said = [f"{f} above {' and '.join(p)}" for f, p in worse.items() if p]
        sentence = (
            f"State `{state}`: every fused waypoint head's test L1 at most its parts' (state alone, images "
            f"alone) {'held' if not said else 'did not hold: ' + '; '.join(said)}."
        )
        out[state] = {
            **{n: aggregate([s["waypoints"][n] for s in per_seed]) for n in (*parts, *fused)},
            "differences": differences,
            "fused_at_most_parts_held": not said,
            "sentence": sentence,
        }
    return out


COMPARED_HORIZON = 10  # frames (0.5 s at 20 Hz): where the world model's modes are compared
# validation windows the detail weights are fitted on: five weights a horizon need few (on
# results/standard, 100 and 400 windows chose the same weights but four, and the means moved < 0.001)
DETAIL_FIT_WINDOWS = 100


def world_model_results(seeds: list[_Seed], config: ExperimentConfig) -> dict[str, Any]:
    """The KARNets and the baselines at every horizon, mean ± std over seeds, and paired differences
    with 95 % intervals at COMPARED_HORIZON (or the nearest scored one): the modes against each other
    and against copying the last frame and the ego-motion warp, per state form."""
    first = seeds[0].world
    if not first:
        return {}
    sample = next(iter(first.values()))
    names = list(first)
    out: dict[str, Any] = {
        "horizons": list(sample.horizons),
        "horizons_s": [h * sample.frame_interval_s for h in sample.horizons],
        "windows": len(sample.model),
    }
    series = {name: np.stack([s.world[name].model for s in seeds]) for name in names}  # (S, W, H)
    series |= {b: np.stack([s.world[names[0]].baselines[b] for s in seeds]) for b in sample.baselines}
    for name in names:
        out[name] = _horizon_means(series[name], sample.horizons)
    out["baselines"] = {b: _horizon_means(series[b], sample.horizons) for b in sample.baselines}
    at = min(range(len(sample.horizons)), key=lambda i: abs(sample.horizons[i] - COMPARED_HORIZON))
    out["compared_horizon"] = sample.horizons[at]
    out["comparison"] = {
        str(state): paired_score_differences(
            {k: v[:, :, at] for k, v in series.items()},
            _world_pairs([n for n in names if n == "none" or n.endswith(f"-{state}")], list(sample.baselines))
            + ([("none", "none-absolute")] if "none-absolute" in names else []),
            resamples=config.bootstrap,
            block=_world_block(config),
        )
        for state in config.states
    }
    if all(s.detail[name] is not None for s in seeds for name in names):
        out["detail"] = _detail_results(seeds, names, config)
    return out


def _detail_results(seeds: list[_Seed], names: list[str], config: ExperimentConfig) -> dict[str, Any]:
    """Each KARNet read out with the last frame's detail (world_model's module docstring) at the weights
    fitted on its validation split: means over seeds per horizon, and at 1 frame and at the compared
    horizon paired differences against copying the last frame and the autoencoder's ceiling."""
    sample = seeds[0].world[names[0]]
    horizons = sample.horizons
    series = {name: np.stack([s.world[name].with_detail(_fitted(s, name)) for s in seeds]) for name in names}
    out: dict[str, Any] = {"fit_split": DETAIL_FIT_SPLIT}
    for name in names:
        weights = [list(_fitted(s, name)) for s in seeds]
        out[name] = {"weights_per_seed": weights, **_horizon_means(series[name], horizons)}
    baselines = {
        b: np.stack([s.world[names[0]].baselines[b] for s in seeds]) for b in ("copy_last", "ae_ceiling")
    }
    compared = {
        h: i
        for i, h in enumerate(horizons)
        if h == min(horizons) or h == _nearest(horizons, COMPARED_HORIZON)
    }
    out["comparison"] = {
        f"horizon_{h}": paired_score_differences(
            {k: v[:, :, i] for k, v in (series | baselines).items()},
            [(name, b) for name in names for b in baselines],
            resamples=config.bootstrap,
            block=_world_block(config),
        )
        for h, i in compared.items()
    }
    return out


def _world_block(config: ExperimentConfig) -> int:
    """Windows resampled together in the world model's intervals: spread ones (world_model_windows set)
    one by one, every window of the split (consecutive, overlapping) in blocks."""
    return config.bootstrap_block if config.world_model_windows is None else 1


def _at_most(windows: int | None, limit: int) -> int:
    return limit if windows is None else min(windows, limit)


def _fitted(seed: _Seed, name: str) -> tuple[float, ...]:
    weights = seed.detail[name]
    if weights is None:  # world_model_results reads the detail only where every KARNet has weights
        raise ValueError(f"seed {seed.seed}: KARNet {name} has no detail weights")
    return weights


def _nearest(horizons: tuple[int, ...], wanted: int) -> int:
    return min(horizons, key=lambda h: abs(h - wanted))


def _horizon_means(values: np.ndarray, horizons: tuple[int, ...]) -> dict[str, Any]:
    """{"horizon_<n>": {"msssim_mean", "msssim_std", "msssim_per_seed"}} of (S, W, H) scores."""
    out: dict[str, Any] = {}
    for i, h in enumerate(horizons):
        per_seed = values[:, :, i].mean(axis=1)
        out[f"horizon_{h}"] = {
            "msssim_mean": float(per_seed.mean()),
            "msssim_std": float(per_seed.std(ddof=1)) if len(per_seed) > 1 else 0.0,
            "msssim_per_seed": per_seed.tolist(),
        }
    return out


def _world_pairs(models: list[str], baselines: list[str]) -> list[tuple[str, str]]:
    """Each fused mode against no state, early against late, and every model against the easy answers."""
    fused = [m for m in models if m != "none"]
    pairs = [(m, "none") for m in fused]
    early, late = [m for m in fused if m.startswith("early")], [m for m in fused if m.startswith("late")]
    pairs += [(e, lt) for e in early for lt in late]
    return pairs + [(m, b) for m in models for b in baselines if b in ("copy_last", "ego_warp")]
