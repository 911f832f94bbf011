"""Training in several processes (torchrun) with DistributedDataParallel; a no-op in one process.

`torchrun --nproc-per-node N -m karnet_cli train ...` starts N copies of the command with RANK, WORLD_SIZE
and LOCAL_RANK set; `init` joins them into one process group (gloo on CPU, NCCL on CUDA, each process on
cuda:LOCAL_RANK). Without WORLD_SIZE the loop runs the same code in one process of world size 1.

What keeps the result independent of the number of processes:

- every rank draws the same global batch order (`WindowBatches`, a function of seed and epoch) and takes
  its contiguous slice (`Shard`); `--batch-size` is the global batch, so it must divide by the world size;
- each rank's loss is the mean over its equal slice (the classifier's weighted sum is divided by the slice
  size too), so DDP's average of the gradients is the gradient of the global batch's mean loss;
- BatchNorm sees the global batch: torch's SyncBatchNorm on CUDA, `CpuSyncBatchNorm` on CPU (torch's
  supports only accelerators);
- evaluation batches are dealt out round-robin (`Strided`) and the sums behind the scores added up.

Rank 0 alone touches the run folder (`from_main` runs a read or write there and hands the outcome, or its
error, to every rank), so ranks on other nodes need not see the folder for a fresh run.
"""

from __future__ import annotations

import atexit
import json
import logging
import os
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any, TypeVar, cast

import numpy as np
import numpy.typing as npt
import torch
import torch.distributed as dist
from torch import Tensor, nn
from torch.utils.data import Sampler

from karnet_data.config import canonical_json
from karnet_data.errors import ConfigError, KarnetError
from karnet_models.errors import RunError
from karnet_models.windows import Batch, WindowBatches

log = logging.getLogger(__name__)

T = TypeVar("T")


@dataclass(frozen=True)
class Group:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def launched() -> bool:
    """Whether torchrun (or another launcher of its kind) started this process."""
    return "WORLD_SIZE" in os.environ


def group() -> Group:
    """This process's place: from the process group once `init` ran, else from torchrun's variables."""
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if dist.is_available() and dist.is_initialized():
        return Group(dist.get_rank(), dist.get_world_size(), local)
    return Group(int(os.environ.get("RANK", "0")), int(os.environ.get("WORLD_SIZE", "1")), local)


def is_main() -> bool:
    """Rank 0, the one process that writes checkpoints, metrics, pictures and caches."""
    return group().main


def local_device(device: torch.device) -> torch.device:
    """Under torchrun each process takes the GPU of its LOCAL_RANK; elsewhere `device` as it is."""
    if device.type != "cuda" or not launched():
        return device
    place = group()
    if device.index is not None and place.world > 1:
        raise ConfigError(
            f"--device {device}: under torchrun each process takes cuda:LOCAL_RANK; pass --device cuda or auto"
        )
    if place.local_rank >= torch.cuda.device_count():
        raise ConfigError(
            f"LOCAL_RANK {place.local_rank} but {torch.cuda.device_count()} GPU(s) here: pass torchrun "
            "--nproc-per-node at most the number of GPUs of each node"
        )
    return torch.device("cuda", place.local_rank)


def init(device: torch.device) -> Group:
    """Join torchrun's process group (once; left at exit); a group of one without torchrun."""
    if not launched():
        return Group()
    if not dist.is_initialized():
        backend = "nccl" if device.type == "cuda" else "gloo"
        if device.type == "cuda":
            torch.cuda.set_device(device)  # NCCL's objects and collectives go to this process's GPU
        dist.init_process_group(backend)
        atexit.register(close)
        log.info("rank %d of %d joined (%s)", dist.get_rank(), dist.get_world_size(), backend)
    return group()


def close() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


# ---- collectives that are plain calls in one process ----------------------------------------------------


def from_main(read_or_write: Callable[[], T]) -> T:
    """`read_or_write()` on rank 0, its result (or its error, raised on every rank) on all ranks."""
    place = group()
    if place.world == 1:
        return read_or_write()
    box: list[object] = [None]
    failure: BaseException | None = None
    if place.main:
        try:
            box = [("ok", read_or_write())]
        except KarnetError as err:
            box, failure = [("error", err)], err
        except BaseException as err:  # a bug, or Ctrl-C: its traceback on rank 0, one line on the others
            box, failure = (
                [("error", RunError(f"rank 0 failed: {type(err).__name__}: {err}".rstrip(": ")))],
                err,
            )
    dist.broadcast_object_list(box, src=0)
    if failure is not None:
        raise failure
    kind, value = cast(tuple[str, Any], box[0])
    if kind == "error":
        raise cast(BaseException, value)
    return cast(T, value)


def _collective_device() -> torch.device:
    return (
        torch.device("cuda", torch.cuda.current_device())
        if dist.get_backend() == "nccl"
        else torch.device("cpu")
    )


def all_sum(values: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Element-wise sum over the ranks (float64: counts stay exact to 2**53)."""
    if group().world == 1:
        return values
    tensor = torch.from_numpy(np.ascontiguousarray(values, dtype=np.float64)).to(_collective_device())
    dist.all_reduce(tensor)
    return cast(npt.NDArray[np.float64], tensor.cpu().numpy())


def batch_scores(loss: float, count: int, correct: int | None) -> tuple[float, float | None]:
    """The global batch's mean loss and accuracy from each rank's slice mean (equal slices)."""
    if group().world == 1:
        return loss, None if correct is None else correct / count
    total = all_sum(np.array([loss * count, count, correct or 0], dtype=np.float64))
    return float(total[0] / total[1]), None if correct is None else float(total[2] / total[1])


def _flatten(value: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(value, Mapping):
        out: dict[str, Any] = {}
        for key in sorted(value):
            out |= _flatten(value[key], f"{prefix}{key}.")
        return out
    return {prefix[:-1]: value}


def disagreement(configs: list[dict[str, Any]]) -> str | None:
    """A one-line account of the first rank whose config differs from rank 0's, or None."""
    base = _flatten(configs[0])
    for rank, config in enumerate(configs[1:], start=1):
        other = _flatten(config)
        keys = [k for k in sorted(set(base) | set(other)) if base.get(k) != other.get(k)]
        if keys:
            shown = "; ".join(f"{k} = {other.get(k)!r} (rank 0: {base.get(k)!r})" for k in keys[:3])
            more = f" and {len(keys) - 3} more" if len(keys) > 3 else ""
            return (
                f"the torchrun processes disagree on the run config: rank {rank} has {shown}{more}; start "
                "every node with the same command, options and dataset version"
            )
    return None


def agree(config: dict[str, Any]) -> None:
    """ConfigError on every rank (one line, naming the first differing rank) unless all ranks have
    `config`; compared as canonical JSON, so the check is of values, not of object identity."""
    place = group()
    if place.world == 1:
        return
    gathered: list[object] = [None] * place.world
    dist.all_gather_object(gathered, canonical_json(config))
    problem = disagreement([json.loads(cast(str, text)) for text in gathered])
    if problem is not None:
        raise ConfigError(problem)


# ---- batches ----------------------------------------------------------------------------------------------


def check_batch(batch_size: int, place: Group) -> None:
    if batch_size % place.world:
        raise ConfigError(
            f"--batch-size {batch_size} is the global batch and must split evenly over the {place.world} "
            f"processes; pass a multiple of {place.world}"
        )


class Shard(Sampler[list[int]]):
    """This rank's contiguous slice of every global training batch of `batches`."""

    def __init__(self, batches: WindowBatches, place: Group) -> None:
        check_batch(batches.batch_size, place)
        self.batches = batches
        self.place = place

    def __len__(self) -> int:
        return len(self.batches)

    def __iter__(self) -> Iterator[list[int]]:
        per = self.batches.batch_size // self.place.world
        start = self.place.rank * per
        for batch in self.batches:
            yield batch[start : start + per]


class Strided(Sampler[list[int]]):
    """Every world-th batch of `batches`, from this rank's: the evaluation batches dealt out."""

    def __init__(self, batches: Sampler[list[int]], place: Group) -> None:
        self.batches = batches
        self.place = place

    def __len__(self) -> int:
        return max(0, -(-(len(cast(Any, self.batches)) - self.place.rank) // self.place.world))

    def __iter__(self) -> Iterator[list[int]]:
        for i, batch in enumerate(self.batches):
            if i % self.place.world == self.place.rank:
                yield batch


# ---- the model ----------------------------------------------------------------------------------------------


class _SumOverRanks(torch.autograd.Function):
    """all_reduce(SUM) with its gradient: each rank's input feeds every rank's output, so the gradient
    of an input is the sum over the ranks of the output's gradients."""

    @staticmethod
    def forward(ctx: Any, tensor: Tensor) -> Tensor:
        out = tensor.clone()
        dist.all_reduce(out)
        return out

    @staticmethod
    def backward(ctx: Any, grad: Tensor) -> Tensor:
        out = grad.clone()
        dist.all_reduce(out)
        return out


class CpuSyncBatchNorm(nn.modules.batchnorm._BatchNorm):
    """BatchNorm over the global batch on CPU (gloo): the per-channel sums are all-reduced with the
    differentiable all_reduce, so the backward pass adds the other ranks' terms as torch's SyncBatchNorm
    does on GPU. Same parameters and buffers as BatchNorm, so checkpoints load into the plain model."""

    def _check_input_dim(self, input: Tensor) -> None:
        if input.dim() < 2:
            raise ValueError(f"expected at least 2D input (got {input.dim()}D input)")

    def forward(self, input: Tensor) -> Tensor:
        if not (self.training and dist.is_initialized() and dist.get_world_size() > 1):
            return super().forward(input)
        channels = input.shape[1]
        dims = [0, *range(2, input.dim())]
        wide = input.double()  # sum of squares minus squared sum: float64 keeps it from cancelling
        local = torch.cat(
            [wide.sum(dims), (wide * wide).sum(dims), wide.new_tensor([input.numel() / channels])]
        )
        total = cast(Tensor, _SumOverRanks.apply(local))  # type: ignore[no-untyped-call]
        count = total[-1]
        mean = total[:channels] / count
        var = (total[channels : 2 * channels] / count - mean * mean).clamp_min(0.0)
        self._track(mean.detach(), var.detach(), float(count.detach()))
        shape = [1, channels] + [1] * (input.dim() - 2)
        scale = torch.rsqrt(var + self.eps).to(input.dtype)
        out = (input - mean.to(input.dtype).view(shape)) * scale.view(shape)
        if self.weight is not None and self.bias is not None:
            out = out * self.weight.view(shape) + self.bias.view(shape)
        return out

    @torch.no_grad()
    def _track(self, mean: Tensor, var: Tensor, count: float) -> None:
        """The running statistics, updated as BatchNorm updates them (the variance unbiased)."""
        if not self.track_running_stats or self.running_mean is None or self.running_var is None:
            return
        if self.num_batches_tracked is not None:
            self.num_batches_tracked.add_(1)
        factor = self.momentum
        if factor is None:
            factor = 1.0 / float(self.num_batches_tracked or 1)
        unbiased = var * count / max(count - 1.0, 1.0)
        self.running_mean.mul_(1 - factor).add_(mean.to(self.running_mean.dtype), alpha=factor)
        self.running_var.mul_(1 - factor).add_(unbiased.to(self.running_var.dtype), alpha=factor)


def _cpu_sync(module: nn.Module) -> nn.Module:
    if isinstance(module, nn.modules.batchnorm._BatchNorm) and not isinstance(module, CpuSyncBatchNorm):
        synced = CpuSyncBatchNorm(
            module.num_features, module.eps, module.momentum, module.affine, module.track_running_stats
        )
        synced.weight, synced.bias = module.weight, module.bias  # the same Parameters the optimiser holds
        synced.running_mean, synced.running_var = module.running_mean, module.running_var
        synced.num_batches_tracked = module.num_batches_tracked
        synced.train(module.training)
        return synced
    for name, child in module.named_children():
        module.add_module(name, _cpu_sync(child))
    return module


def sync_batchnorm(model: nn.Module, device: torch.device, place: Group) -> nn.Module:
    """`model` with each BatchNorm normalising over the global batch (unchanged in one process)."""
    has_bn = any(isinstance(m, nn.modules.batchnorm._BatchNorm) for m in model.modules())
    if place.world == 1 or not has_bn:
        return model
    if device.type == "cuda":
        return cast(nn.Module, nn.SyncBatchNorm.convert_sync_batchnorm(model))  # type: ignore[no-untyped-call]
    return _cpu_sync(model)


class _Steps(nn.Module):
    """The step function as a module's forward, so DDP sees every step (the step functions call model
    methods such as `classify` and `predict_frames`, which DDP's forward would not see)."""

    def __init__(self, model: nn.Module, step: Callable[[nn.Module, Batch], Any]) -> None:
        super().__init__()
        self.model = model
        self.step = step

    def forward(self, batch: Batch) -> Any:
        return self.step(self.model, batch)


def stepper(
    model: nn.Module,
    step: Callable[[nn.Module, Batch], T],
    device: torch.device,
    place: Group,
    *,
    unused: bool = False,
) -> Callable[[Batch], T]:
    """The training step: `step(model, batch)` in one process, through DDP (gradients averaged over
    the ranks during backward) in several; `unused`: some trained parameters may miss a step."""
    if place.world == 1:
        return lambda batch: step(model, batch)
    ids = [device.index] if device.type == "cuda" else None
    wrapped = nn.parallel.DistributedDataParallel(
        _Steps(model, step), device_ids=ids, find_unused_parameters=unused
    )
    return lambda batch: cast(T, wrapped(batch))
