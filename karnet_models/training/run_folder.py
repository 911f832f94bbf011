"""A run folder on disk: its config.json, its checkpoints and its metrics.csv (names in `config`).

Checkpoints hold only tensors and plain containers, so `torch.load(..., weights_only=True)` reads them.
A RunConfig is written in the form it had when it held one optional model per stage: the model under its
stage's key (`config.MODEL_KEYS`), null under the others, so every run folder written before reads as
it did and a new one has the same bytes.
Under torchrun rank 0 alone calls what reads or writes here (see `distributed.from_main`).
"""

from __future__ import annotations

import csv
import errno
import functools
import io
import json
import os
import pickle
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Concatenate, ParamSpec, TypeVar

import torch
from torch import nn
from torch.optim.lr_scheduler import LRScheduler

from karnet_data.config import canonical_json, from_dict, to_dict
from karnet_data.errors import ConfigError, KarnetError, refused_write, write_error
from karnet_data.files import discard
from karnet_data.format.schema import MANIFEST_PATH
from karnet_models.errors import RunError
from karnet_models.training import distributed
from karnet_models.training.config import (
    BEST_CHECKPOINT,
    CHECKPOINT_FORMAT,
    CONFIG_FILE,
    LAST_CHECKPOINT,
    METRICS_COLUMNS,
    METRICS_FILE,
    MODEL_CONFIGS,
    MODEL_KEYS,
    DataRef,
    InitRef,
    RunConfig,
    Stage,
    TrainConfig,
)
from karnet_models.training.tensorboard import Board

P = ParamSpec("P")
R = TypeVar("R")

RUN_KEYS = ("stage", "train", "data", "parents", "init", *MODEL_KEYS.values())


def config_dict(config: RunConfig) -> dict[str, Any]:
    """The JSON form of a RunConfig: its model under its stage's key, null under the other stages'."""
    models = {key: None for key in MODEL_KEYS.values()}
    models[MODEL_KEYS[config.stage]] = to_dict(config.model)
    # `init` only where a run was fine-tuned (--init): every other run's config.json keeps its bytes
    init = {} if config.init is None else {"init": to_dict(config.init)}
    return {
        "stage": config.stage.value,
        "train": to_dict(config.train),
        "data": to_dict(config.data),
        **models,
        "parents": to_dict(config.parents),
        **init,
    }


def config_from_dict(data: Any, where: str) -> RunConfig:
    """`config_dict` read back; a stage's model left null reads as that stage's defaults."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected an object for RunConfig, got {data!r}")
    unknown = sorted(set(data) - set(RUN_KEYS))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown} for RunConfig")
    stage = Stage(data["stage"])
    key, kind = MODEL_KEYS[stage], MODEL_CONFIGS[stage]
    model = _recorded_karnets(data.get(key))
    return RunConfig(
        stage=stage,
        train=from_dict(TrainConfig, data["train"], where=f"{where}.train"),
        data=from_dict(DataRef, data["data"], where=f"{where}.data"),
        model=kind() if model is None else from_dict(kind, model, where=f"{where}.{key}"),
        parents=dict(data.get("parents", {})),
        init=None if data.get("init") is None else from_dict(InitRef, data["init"], where=f"{where}.init"),
    )


def _recorded_karnets(model: Any) -> Any:
    """A recorded model config with every KARNet in it that predates `predict` read as the paper's
    form, the one it was trained with (the field's default is the predicted change since then)."""
    if not isinstance(model, dict):
        return model
    out = {k: _recorded_karnets(v) for k, v in model.items()}
    if "fusion" in out and "hidden_dim" in out and "predict" not in out:
        out["predict"] = "absolute"
    return out


def read_run_config(run_dir: Path, *, expect: Stage | None = None, flag: str = "--model") -> RunConfig:
    """The RunConfig of a run folder; RunError if it is no run, or a run of another stage."""
    path = run_dir / CONFIG_FILE
    if not path.is_file():
        made_by = f"`karnet train {expect}`" if expect is not None else "`karnet train`"
        raise RunError(
            f"{run_dir}: not a run folder (no {CONFIG_FILE}); pass to {flag} the --out of {made_by}"
        )
    try:
        data = json.loads(path.read_text())
        config = config_from_dict(data["config"], where=str(path))
    except (json.JSONDecodeError, KeyError, TypeError, ValueError, KarnetError) as err:
        raise RunError(f"{path}: unreadable run config ({err}); train the run again") from None
    if expect is not None and config.stage is not expect:
        raise RunError(
            f"{run_dir} holds a `{config.stage}` run, but {flag} needs the --out of `karnet train {expect}`"
        )
    return config


# What torch.load raises on a file that is no checkpoint: truncated, garbage, or a pickle of other objects
# (weights_only refuses those; its message advises weights_only=False, which must never reach a user).
UNREADABLE = (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, TypeError, KeyError, IndexError,
              AttributeError, OSError)  # fmt: skip
RESUME_KEYS = ("model", "optimizer", "scheduler", "position", "rng")


def read_checkpoint(path: Path, keys: tuple[str, ...] = ("model",)) -> dict[str, Any]:
    """torch.load with weights_only=True; a RunError in one line for a file that is no such checkpoint."""
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except UNREADABLE as err:
        raise RunError(
            f"{path}: not a readable karnet checkpoint ({type(err).__name__}); it is damaged or another "
            "file; train the run again (or --resume from its other checkpoint)"
        ) from None
    missing = [k for k in keys if not isinstance(checkpoint, dict) or not isinstance(checkpoint.get(k), dict)]
    if missing:
        raise RunError(
            f"{path}: not a karnet checkpoint (no {', '.join(repr(k) for k in missing)} table); "
            "train the run again"
        )
    result: dict[str, Any] = checkpoint
    return result


def load_checkpoint(run_dir: Path, which: str = BEST_CHECKPOINT) -> dict[str, Any]:
    """A checkpoint of a run (best.pt, falling back to last.pt), loaded with weights_only=True."""
    for name in (which, LAST_CHECKPOINT):
        path = run_dir / name
        if path.is_file():
            return read_checkpoint(path)
    raise RunError(
        f"{run_dir}: no checkpoint ({which} or {LAST_CHECKPOINT}); train or --resume the run first"
    )


def load_weights(model: nn.Module, checkpoint: dict[str, Any], source: Path) -> None:
    """Load a checkpoint's weights, as a RunError (not a long traceback) when the shapes differ."""
    try:
        model.load_state_dict(checkpoint["model"])
    except RuntimeError as err:
        first = str(err).splitlines()[1].strip() if len(str(err).splitlines()) > 1 else str(err)
        raise RunError(f"{source}: checkpoint does not fit this model ({first}); train it again") from None


def config_differences(old: Any, new: Any, label: str = "asked", prefix: str = "") -> list[str]:
    """`field = old (label new)` for every leaf where two config dicts differ, in key order."""
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for key in sorted(set(old) | set(new)):
            out += config_differences(old.get(key), new.get(key), label, f"{prefix}{key}.")
        return out
    return [] if old == new else [f"{prefix[:-1]} = {old!r} ({label} {new!r})"]


def identity(config: RunConfig) -> dict[str, Any]:
    """What a resumed run must share with its start: all but where the data and parents were found."""
    data = config_dict(config)
    data["data"].pop("path")
    data.pop("parents")
    if "init" in data:
        data["init"].pop("run")  # where the init run was found; its dataset version must agree
    return data


def refuse_existing_run(run_dir: Path, resume: bool) -> None:
    """A fresh run never writes into a folder that holds one; stages that cache features there call this
    before writing them."""
    if not resume and (run_dir / CONFIG_FILE).exists():
        raise RunError(f"{run_dir} already holds a run; pass --resume to continue it, or choose a new --out")


def resumed_config(run_dir: Path, stage: Stage, resume: bool) -> RunConfig | None:
    """With resume, the config of the `stage` run in `run_dir` (None for a fresh run, or none there)."""
    if resume and (run_dir / CONFIG_FILE).is_file():
        return read_run_config(run_dir, expect=stage, flag="--out")
    return None


def _refuse_inside_dataset(run_dir: Path, data: str) -> None:
    """A run inside its dataset's folder would add files the manifest does not list (verify fails)."""
    if "://" in data:
        return
    dataset = Path(data).resolve()
    if run_dir.resolve().is_relative_to(dataset):
        raise RunError(
            f"--out {run_dir} is inside the dataset {data}: a run there changes the dataset's files; "
            "choose an --out outside it"
        )


def check_run_dir(run_dir: Path, data: str, resume: bool) -> None:
    """Refuse, before anything is written, an `--out` a run must not write: the working folder (or one
    holding it), a file, a folder inside the dataset `data`, a folder that holds a run without
    `resume`, and any non-empty folder that is not a run (its metrics.csv or loss.png are not ours).
    Every stage calls this first; `prepare_run_dir` again."""
    if Path.cwd().resolve().is_relative_to(run_dir.resolve()):
        raise RunError(
            f"--out {run_dir}: is the working folder (or holds it), and a run fills its folder; pass a new "
            f"folder such as --out runs/NAME"
        )
    if run_dir.exists() and not run_dir.is_dir():
        raise RunError(f"--out {run_dir}: exists and is not a folder; choose another --out")
    if (Path(data) / MANIFEST_PATH).is_file():  # not a dataset: opening it fails first, writing nothing
        _refuse_inside_dataset(run_dir, data)
    if (run_dir / CONFIG_FILE).is_file():
        refuse_existing_run(run_dir, resume)
    elif run_dir.is_dir() and not all(_cache_left(p) for p in run_dir.iterdir()):
        raise RunError(
            f"--out {run_dir}: a non-empty folder that is not a run (no {CONFIG_FILE}); a run is written into "
            "a new or empty folder, or continued in its own: choose another --out"
        )


def _cache_left(path: Path) -> bool:
    """A head's feature cache (features-SPLIT.pt), written before config.json: what a run stopped while
    extracting features leaves, and the same command continues from."""
    return path.is_file() and path.name.startswith("features-") and path.suffix == ".pt"


def prepare_run_dir(
    run_dir: Path, config: RunConfig, resume: bool, provenance: Mapping[str, Any] | None = None
) -> None:
    """Check a run to resume against `config`, or create a fresh run folder and its config.json (the
    stages check `--out` first, `check_run_dir`, before they write anything). `provenance` (what made
    the run, see `provenance.py`) goes beside the config, or under "resumes" for a resume."""
    if resume:
        if not (run_dir / CONFIG_FILE).is_file():
            raise RunError(f"{run_dir}: nothing to resume (no {CONFIG_FILE}); run without --resume")
        stored = read_run_config(run_dir, expect=config.stage, flag="--out")
        differences = config_differences(identity(stored), identity(config))
        if differences:
            raise RunError(
                f"{run_dir}: cannot resume, the run was started with {'; '.join(differences)}; "
                "resume with the same options (or leave them out), or train into a new --out"
            )
        if provenance is not None:
            _record_resume(run_dir / CONFIG_FILE, provenance)
        return  # without last.pt (stopped before its first checkpoint) it starts again from step 0
    refuse_existing_run(run_dir, resume)
    _refuse_inside_dataset(run_dir, config.data.path)
    run_dir.mkdir(parents=True, exist_ok=True)
    record = {
        "stage": str(config.stage),
        "config": config_dict(config),
        "dataset": {
            "path": config.data.path,
            "version_id": config.data.version_id,
            "recipe_id": config.data.recipe_id,
        },
        "parents": dict(config.parents),
        **({} if provenance is None else {"provenance": dict(provenance)}),
    }
    (run_dir / CONFIG_FILE).write_text(canonical_json(record))


def _record_resume(path: Path, provenance: Mapping[str, Any]) -> None:
    """Append a resume's provenance to config.json; never read back, so the config stays as it was."""
    record = json.loads(path.read_text())
    record.setdefault("resumes", []).append(dict(provenance))
    path.write_text(canonical_json(record))


def save_checkpoint(
    path: Path,
    config: RunConfig,
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: LRScheduler,
    position: Mapping[str, Any],
) -> None:
    """Everything a resumed run needs, `position` being the loop's counters as plain values."""
    rng: dict[str, Any] = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available():
        rng["cuda"] = torch.cuda.get_rng_state_all()
    checkpoint = {
        "format": CHECKPOINT_FORMAT,
        "stage": str(config.stage),
        "model": model.state_dict(),
        "optimizer": optimizer.state_dict(),
        "scheduler": scheduler.state_dict(),
        "position": dict(position),
        "rng": rng,
        "config": config_dict(config),
    }
    buffer = io.BytesIO()  # serialised here, written by Python: a full disk is an OSError with its errno
    torch.save(checkpoint, buffer)
    tmp = path.with_suffix(".pt.tmp")
    try:
        tmp.write_bytes(buffer.getbuffer())
        os.replace(tmp, path)  # a stop mid-write never leaves a broken checkpoint
    finally:
        discard(tmp)


def open_run(
    run_dir: Path, config: RunConfig, resume: bool, provenance: Mapping[str, Any] | None = None
) -> tuple[dict[str, Any] | None, list[dict[str, str]]]:
    """`prepare_run_dir`, then what a resume continues from: last.pt and the metrics rows logged up to
    it (None and no rows for a fresh run, or one stopped before its first checkpoint)."""
    prepare_run_dir(run_dir, config, resume, provenance)
    if not (resume and (run_dir / LAST_CHECKPOINT).is_file()):
        return None, []
    checkpoint = read_checkpoint(run_dir / LAST_CHECKPOINT, RESUME_KEYS)
    position = checkpoint["position"]
    last = {"train": int(position["step"]), "val": int(position["last_eval_step"])}
    rows = [r for r in read_metrics(run_dir / METRICS_FILE) if int(r["step"]) <= last[r["phase"]]]
    return checkpoint, rows


def restore_checkpoint(
    model: nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: LRScheduler,
    checkpoint: Mapping[str, Any],
    run_dir: Path,
) -> dict[str, Any]:
    """Load a checkpoint of `open_run` into the model, optimiser, scheduler and RNG; returns the saved
    position."""
    load_weights(model, dict(checkpoint), run_dir / LAST_CHECKPOINT)
    optimizer.load_state_dict(checkpoint["optimizer"])
    scheduler.load_state_dict(checkpoint["scheduler"])
    torch.set_rng_state(checkpoint["rng"]["torch"])
    if "cuda" in checkpoint["rng"] and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(checkpoint["rng"]["cuda"])
    position: dict[str, Any] = checkpoint["position"]
    return position


def read_metrics(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


class MetricsLog:
    """metrics.csv, appended row by row, starting from `rows` (those a resumed run keeps, see `open_run`).

    With a `board`, every row also goes to the TensorBoard events; on resume the rows kept are written
    to it again (the board starts its files afresh), so the events say what metrics.csv says.
    write=False (the ranks other than 0) keeps the rows in memory only.
    """

    def __init__(
        self, path: Path, rows: list[dict[str, str]], board: Board | None = None, *, write: bool = True
    ) -> None:
        self.path = path
        self.board = board
        self.write = write
        self.rows = list(rows)
        if write:
            with path.open("w", newline="") as f:
                writer = csv.DictWriter(f, METRICS_COLUMNS)
                writer.writeheader()
                writer.writerows(self.rows)
        if board is not None:
            board.rows(self.rows)

    def append(self, **row: object) -> None:
        text = {k: ("" if row.get(k) is None else str(row[k])) for k in METRICS_COLUMNS}
        self.rows.append(text)
        if self.write:
            with self.path.open("a", newline="") as f:
                csv.DictWriter(f, METRICS_COLUMNS).writerow(text)
        if self.board is not None:
            self.board.row(text)  # the text written, so a replay on resume logs the same values


# What torch.save says when it writes to a path and the disk refuses (no errno in the text).
_TORCH_WRITE_FAILED = ("inline_container", "PytorchStreamWriter", "cannot be opened", "file write failed")
SPACE_MARGIN_BYTES = 1 << 20  # a disk with less than this free counts as full when torch gives no errno


@contextmanager
def writes_run(run_dir: Path) -> Iterator[None]:
    """A stage's whole run: a full, read-only or forbidden disk becomes one WriteError naming the file
    (or `run_dir`), and on any failure or stop the run's temporary files (`*.pt.tmp`: a checkpoint or
    a feature cache being written) are removed. The complete files (last.pt, config.json) stay."""
    try:
        yield
    except (OSError, RuntimeError) as err:
        _remove_temporaries(run_dir)
        converted = write_error(err, getattr(err, "filename", None) or run_dir)
        if (
            converted is None
            and isinstance(err, RuntimeError)
            and any(t in str(err) for t in _TORCH_WRITE_FAILED)
        ):
            converted = write_error(_diagnosed(run_dir, err), run_dir)
        if converted is None:
            raise
        raise converted from None
    except BaseException:
        _remove_temporaries(run_dir)
        raise


def _remove_temporaries(run_dir: Path) -> None:
    for tmp in run_dir.glob("*.tmp") if run_dir.is_dir() else ():
        discard(tmp)


def _diagnosed(run_dir: Path, err: RuntimeError) -> OSError:
    """torch.save to a path reports a refused write without its errno: tell it from the folder."""
    if refused_write(err) is not None:
        return OSError(refused_write(err), str(err))
    try:
        vfs = os.statvfs(run_dir)
    except OSError as probe:
        return probe
    if vfs.f_flag & os.ST_RDONLY:
        return OSError(errno.EROFS, os.strerror(errno.EROFS))
    if not os.access(run_dir, os.W_OK):
        return OSError(errno.EACCES, os.strerror(errno.EACCES))
    if vfs.f_bavail * vfs.f_frsize < SPACE_MARGIN_BYTES:
        return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    return OSError(errno.EIO, str(err))  # not the disk's refusal that we can tell: left as it is


def run_entry(train: Callable[Concatenate[Path, Path, P], R]) -> Callable[Concatenate[Path, Path, P], R]:
    """A stage's entry point `train(data, out, ...)`: `--out` checked before anything is written
    (`check_run_dir`, on rank 0: the others write nothing), and the run's writes guarded (`writes_run`)."""

    @functools.wraps(train)
    def run(data: Path, out: Path, /, *args: P.args, **kwargs: P.kwargs) -> R:
        if distributed.is_main():
            check_run_dir(out, str(data), bool(kwargs.get("resume", False)))
        with writes_run(out):
            return train(data, out, *args, **kwargs)

    return run
