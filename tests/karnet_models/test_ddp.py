"""Training under torchrun: 2 processes (gloo, CPU) give the weights of 1 with the same global batch.

The torchrun tests start real `python -m torch.distributed.run --standalone --nproc-per-node 2` launches
(a few seconds each, mostly two interpreters importing torch); the rest are unit tests of the pieces.
"""

from __future__ import annotations

import csv
import json
import multiprocessing
import os
import subprocess
import sys
import textwrap
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np
import pytest
import torch

from karnet_data.errors import ConfigError
from karnet_models.classifier import ClassifierInput
from karnet_models.losses import Loss
from karnet_models.training import distributed
from karnet_models.training.config import HEAD_WEIGHT_DECAY, TrainConfig
from karnet_models.training.distributed import Group, Shard, Strided, disagreement
from karnet_models.training.stages import Runtime, train_autoencoder, train_classifier
from karnet_models.windows import WindowBatches
from tests.karnet_models.test_train import SMALL_AE

CLASSIFIER = ["--input", "ekf", "--window", "2", "--max-steps", "6", "--batch-size", "8", "--lr", "1e-2",
              "--seed", "1", "--checkpoint-every", "2", "--device", "cpu"]  # fmt: skip
AE = ["--image-size", "32", "--widths", "2,4,8", "--max-steps", "5", "--batch-size", "8", "--loss", "mse",
      "--seed", "1", "--checkpoint-every", "2", "--device", "cpu"]  # fmt: skip
CPU = Runtime(device="cpu")


@pytest.fixture(scope="module")
def small_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from tests.karnet_models.tiny_dataset import write_tiny_dataset

    return write_tiny_dataset(tmp_path_factory.mktemp("ddp") / "dataset", image_size=32)


def _torchrun(*args: str | Path, check: bool = True) -> subprocess.CompletedProcess[str]:
    """2 processes on this machine; one thread each, as the tests' own process runs."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2"]
    done = subprocess.run([*command, *map(str, args)], env=env, capture_output=True, text=True, timeout=180)
    if check:
        assert done.returncode == 0, done.stderr[-3000:]
    return done


def _weights(run: Path, name: str = "last.pt") -> dict[str, torch.Tensor]:
    checkpoint = torch.load(run / name, weights_only=True)
    return {k: v for k, v in checkpoint["model"].items() if v.is_floating_point()}


def _recorded(run: Path) -> dict[str, object]:
    record: dict[str, object] = json.loads((run / "config.json").read_text())
    record.pop("provenance")
    return record


def _rows(run: Path) -> list[dict[str, str]]:
    with (run / "metrics.csv").open() as f:
        return list(csv.DictReader(f))


def test_two_processes_train_the_classifier_to_the_weights_of_one(
    small_dataset: Path, tmp_path: Path
) -> None:
    # balanced class weights: each rank divides its weighted sum by its slice, so DDP's mean is the batch's
    _torchrun("-m", "karnet_cli", "train", "classifier", "--data", small_dataset, "--out", tmp_path / "two",
              *CLASSIFIER)  # fmt: skip
    train = TrainConfig(
        epochs=None, max_steps=6, batch_size=8, lr=1e-2, seed=1, window=2, checkpoint_every=2,
        weight_decay=HEAD_WEIGHT_DECAY,  # `train classifier`'s default
    )  # fmt: skip
    train_classifier(
        small_dataset, tmp_path / "one", karnet=None, input=ClassifierInput.EKF, train=train, runtime=CPU
    )
    one, two = tmp_path / "one", tmp_path / "two"
    assert _recorded(one) == _recorded(two)  # all but the provenance: its command line differs
    assert sorted(p.name for p in one.iterdir()) == sorted(p.name for p in two.iterdir())  # no .tmp left
    for name in ("last.pt", "best.pt"):
        a, b = _weights(one, name), _weights(two, name)
        assert a.keys() == b.keys()
        for key in a:
            torch.testing.assert_close(b[key], a[key], rtol=0, atol=1e-5, msg=key)
    rows_one, rows_two = _rows(one), _rows(two)  # rank 0 alone appends: as many rows, the same steps
    assert [(r["step"], r["phase"]) for r in rows_one] == [(r["step"], r["phase"]) for r in rows_two]
    for a_row, b_row in zip(rows_one, rows_two, strict=True):
        assert float(b_row["loss"]) == pytest.approx(float(a_row["loss"]), rel=1e-5)
        assert b_row["accuracy"] == a_row["accuracy"]  # counts added over the ranks, exactly


def test_the_autoencoder_stops_and_resumes_under_two_processes(small_dataset: Path, tmp_path: Path) -> None:
    # a crash at step 3 on rank 0 (the other rank is stopped by torchrun); last.pt holds step 2
    stop = tmp_path / "stop.py"
    stop.write_text(
        textwrap.dedent("""
        import sys
        from karnet_models.training import stages
        fit = stages.fit
        def stopping(task, run_dir, **kwargs):
            def report(event):
                if event.step == 3:
                    raise SystemExit(3)
            return fit(task, run_dir, **{**kwargs, "on_progress": report})
        stages.fit = stopping
        from karnet_cli.app import app
        app(sys.argv[1:], prog_name="karnet")
    """)
    )
    run = tmp_path / "ae"
    stopped = _torchrun(stop, "train", "ae", "--data", small_dataset, "--out", run, *AE, check=False)
    assert stopped.returncode != 0
    assert torch.load(run / "last.pt", weights_only=True)["position"]["step"] == 2
    _torchrun("-m", "karnet_cli", "train", "ae", "--data", small_dataset, "--out", run, "--resume")
    assert torch.load(run / "last.pt", weights_only=True)["position"]["step"] == 5
    rows = _rows(run)
    assert [(r["step"], r["phase"]) for r in rows] == [(str(s), "train") for s in range(1, 6)] + [
        ("5", "val")
    ]
    # the same global batches as one process: the losses agree (the weights only to Adam's amplification
    # of float noise in the conv biases that BatchNorm cancels)
    train = TrainConfig(epochs=None, max_steps=5, batch_size=8, seed=1, loss=Loss.MSE, checkpoint_every=2)
    train_autoencoder(small_dataset, tmp_path / "one", train=train, model=SMALL_AE, runtime=CPU)
    for a_row, b_row in zip(_rows(tmp_path / "one"), rows, strict=True):
        assert float(b_row["loss"]) == pytest.approx(float(a_row["loss"]), rel=1e-4)


def _agree_in_group(rank: int, store: str, config: dict[str, object], out: Connection) -> None:
    torch.distributed.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2)
    try:
        distributed.agree(config)
        out.send(None)
    except ConfigError as err:
        out.send(str(err))
    finally:
        torch.distributed.destroy_process_group()


def test_processes_started_with_different_configs_all_stop_with_one_line(tmp_path: Path) -> None:
    # a real gloo group of 2 forked processes (no torch import to wait for); fit calls `agree` first
    context = multiprocessing.get_context("fork")
    configs = [{"train": {"seed": 0, "lr": 0.1}}, {"train": {"seed": 1, "lr": 0.1}}]
    pipes = [context.Pipe(duplex=False) for _ in configs]
    workers = [
        context.Process(target=_agree_in_group, args=(rank, tmp_path / "store", config, pipes[rank][1]))
        for rank, config in enumerate(configs)
    ]
    for worker in workers:
        worker.start()
    messages = [reading.recv() if reading.poll(60) else "no answer" for reading, _ in pipes]
    for worker in workers:
        worker.join(10)
    assert messages[0] == messages[1]  # every rank raises, so none waits in a collective for the others
    assert "rank 1 has train.seed = 1 (rank 0: 0)" in messages[0] and "\n" not in messages[0]


# ---- the pieces, in one process --------------------------------------------------------------------------


def test_the_ranks_slices_make_up_each_global_batch() -> None:
    batches = WindowBatches(np.repeat(np.arange(10), 4), 8, seed=5, shuffle=True, bucket=2)
    batches.set_epoch(3, start=1)
    shards = [list(Shard(batches, Group(rank, 2, rank))) for rank in range(2)]
    assert len(shards[0]) == len(shards[1]) == len(batches) == 4
    assert [a + b for a, b in zip(*shards, strict=True)] == list(batches)
    val = WindowBatches(np.arange(20), 8, seed=0, shuffle=False)  # 3 batches: 8, 8, 4
    dealt = [list(Strided(val, Group(rank, 2, rank))) for rank in range(2)]
    assert [len(d) for d in dealt] == [len(Strided(val, Group(r, 2, r))) for r in range(2)] == [2, 1]
    assert sorted(i for batch in dealt[0] + dealt[1] for i in batch) == list(range(20))


def test_a_global_batch_that_does_not_split_evenly_names_the_fix() -> None:
    with pytest.raises(ConfigError, match=r"--batch-size 15 is the global batch .* pass a multiple of 2"):
        distributed.check_batch(15, Group(0, 2, 0))
    distributed.check_batch(15, Group())


def test_disagreement_names_the_first_differing_rank_and_field() -> None:
    same = {"train": {"seed": 0, "lr": 0.1}, "stage": "ae"}
    assert disagreement([same, same, same]) is None
    other = {"train": {"seed": 0, "lr": 0.2}, "stage": "ae"}
    text = disagreement([same, same, other])
    assert text is not None and "\n" not in text
    assert "rank 2 has train.lr = 0.2 (rank 0: 0.1)" in text


def test_one_process_is_a_group_of_one(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("WORLD_SIZE", "RANK", "LOCAL_RANK"):
        monkeypatch.delenv(name, raising=False)
    assert distributed.init(torch.device("cpu")) == Group() and distributed.is_main()
    assert distributed.from_main(lambda: 7) == 7
    distributed.agree({"anything": 1})
    assert distributed.batch_scores(2.0, 4, 3) == (2.0, 0.75)


def test_ctrl_c_on_rank_0_in_from_main_releases_the_other_ranks(monkeypatch: pytest.MonkeyPatch) -> None:
    sent: list[object] = []
    monkeypatch.setattr(distributed, "group", lambda: Group(rank=0, world=2))
    monkeypatch.setattr(distributed.dist, "broadcast_object_list", lambda box, src: sent.extend(box))

    def interrupted() -> None:
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        distributed.from_main(interrupted)
    ((kind, error),) = sent  # type: ignore[misc]
    assert kind == "error" and str(error) == "rank 0 failed: KeyboardInterrupt"  # what the others raise


def test_under_torchrun_each_process_takes_the_gpu_of_its_local_rank(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("LOCAL_RANK", "1")
    assert distributed.local_device(torch.device("cpu")) == torch.device("cpu")
    with pytest.raises(
        ConfigError, match=r"--device cuda:0: under torchrun each process takes cuda:LOCAL_RANK"
    ):
        distributed.local_device(torch.device("cuda", 0))
    if torch.cuda.device_count() < 2:
        with pytest.raises(ConfigError, match=r"LOCAL_RANK 1 but .* GPU\(s\) here"):
            distributed.local_device(torch.device("cuda"))
    else:
        assert distributed.local_device(torch.device("cuda")) == torch.device("cuda", 1)
