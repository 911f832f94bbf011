"""The state of a frame reads nothing after the frame, online and offline alike, and labels are the expert's.

- A recorded highway drive replayed sample by sample through the online `FrameObserver` gives the
  dataset's state columns back (the closed loop runs that same code).
- The state of frame k does not change when everything after frame k is cut off.
- On the default recipe the change of the vehicle-frame state between frames k-1 and k follows the
  action decided at k-1 (what moved the car), not the one decided at k (what is to be predicted).
- Perturbations are executed, never labelled: a pulsed frame's action is the expert's clean decision,
  and the expert's plan points back to the lane the pulse pushed the car out of.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from karnet_data.build.pipeline import build_dataset
from karnet_data.format.dataset import open_dataset
from karnet_data.sources.highway import rollout as highway
from karnet_data.sources.highway.perturb import steering_impulses
from karnet_data.sources.highway.rollout import HighwayConfig, HighwaySource, highway_ingest_config
from karnet_data.stages.ego import frame_period_s
from karnet_data.stages.ekf import gyro_reads_zero
from karnet_data.stages.observe import FrameObserver, observe_drive
from karnet_data.stages.targets import EXPERT_PLAN_STREAM

STATE_COLUMNS = ("ekf_corrected", "ekf_predicted", "ego_corrected", "ego_predicted")


@pytest.fixture(scope="module")
def recipe_dataset(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, HighwaySource]:
    """Two short episodes of the default highway recipe, built as `karnet ingest highway` builds them."""
    source = HighwaySource(HighwayConfig(episodes=2, steps=60))
    out = tmp_path_factory.mktemp("causal") / "hw"
    build_dataset(source, highway_ingest_config(), out)
    return out, source


def _columns(root: Path) -> dict[str, dict[str, np.ndarray]]:
    """Per episode: t_ns and the state columns of its written frames, in time order."""
    out: dict[str, dict[str, list]] = {}
    for shard in sorted(open_dataset(root).shard_paths()):
        table = pq.read_table(shard, columns=["episode_id", "t_ns", *STATE_COLUMNS]).to_pydict()
        for i, episode in enumerate(table["episode_id"]):
            rows = out.setdefault(episode, {name: [] for name in ("t_ns", *STATE_COLUMNS)})
            for name in rows:
                rows[name].append(table[name][i])
    result = {}
    for episode, rows in out.items():
        order = np.argsort(rows["t_ns"])
        result[episode] = {name: np.asarray(values)[order] for name, values in rows.items()}
    return result


def test_a_recorded_drive_replayed_online_gives_the_datasets_state_columns(
    recipe_dataset: tuple[Path, HighwaySource],
) -> None:
    root, source = recipe_dataset
    config = highway_ingest_config().ekf
    written = _columns(root)
    for drive in source.drives():
        signals = drive.read_signals()
        imu, gnss, speed = (signals.streams[k] for k in ("imu", "gnss", "speed"))
        observer = FrameObserver(
            config,
            period_s=frame_period_s(signals.camera_t_ns),
            gyro_usable=config.attitude == "gyro" and not gyro_reads_zero(imu),
        )
        events = sorted(
            [(int(t), 0, i) for i, t in enumerate(imu.t_ns)]
            + [(int(t), 1, i) for i, t in enumerate(gnss.t_ns)]
            + [(int(t), 2, i) for i, t in enumerate(speed.t_ns)]
            + [(int(t), 3, i) for i, t in enumerate(signals.camera_t_ns)]
        )
        online: dict[int, np.ndarray] = {}
        for t, kind, i in events:  # as a car delivers them: samples first at equal stamps, then the frame
            if kind == 0:
                observer.imu(t, imu.values[i])
            elif kind == 1:
                lat, lon, alt = (float(v) for v in gnss.values[i])
                observer.gnss(t, (lat, lon, alt))
            elif kind == 2:
                observer.speed(t, float(speed.values[i, 0]))
            else:
                state = observer.frame(t)
                online[t] = np.stack(
                    [state.corrected, state.predicted, state.ego_corrected, state.ego_predicted]
                )
        rows = written[drive.drive_id]
        assert len(rows["t_ns"]) > 40
        for k, t in enumerate(rows["t_ns"]):
            expected = np.stack([rows[name][k] for name in STATE_COLUMNS])
            np.testing.assert_allclose(online[int(t)], expected, atol=1e-6, rtol=0)


def test_the_state_of_a_frame_does_not_change_when_the_future_is_cut_off() -> None:
    drive = HighwaySource(HighwayConfig(episodes=1, steps=80)).drives()[0]
    signals = drive.read_signals()
    config = highway_ingest_config().ekf
    frames = signals.camera_t_ns
    period = frame_period_s(frames)

    def observe(until_ns: int) -> np.ndarray:
        s = {k: signals.streams[k] for k in ("imu", "gnss", "speed")}
        cut = {
            k: dataclasses.replace(v, t_ns=v.t_ns[v.t_ns <= until_ns], values=v.values[v.t_ns <= until_ns])
            for k, v in s.items()
        }
        states = observe_drive(
            cut["imu"], cut["gnss"], frames[frames <= until_ns], config, speed=cut["speed"], gyro_usable=True,
            period_s=period,
        )  # fmt: skip
        return np.hstack(
            [states.ekf.corrected, states.ekf.predicted, states.ego_corrected, states.ego_predicted]
        )

    full, k = observe(int(frames[-1])), 50
    np.testing.assert_array_equal(observe(int(frames[k]))[: k + 1], full[: k + 1])


def test_the_state_change_follows_the_previous_action_not_the_one_to_predict(
    recipe_dataset: tuple[Path, HighwaySource],
) -> None:
    root, _ = recipe_dataset
    tables = [pq.read_table(p).to_pydict() for p in sorted(open_dataset(root).shard_paths())]
    pairs = []  # (Δ yaw rate k-1 -> k, Δ steering label at k, Δ steering label at k-1)
    by_episode: dict[str, list[tuple[int, float, float]]] = {}
    for table in tables:
        for episode, t, ego, steering in zip(
            table["episode_id"], table["t_ns"], table["ego_corrected"], table["steering_rad"], strict=True
        ):
            by_episode.setdefault(episode, []).append((t, ego[3], steering))
    for rows in by_episode.values():
        rows.sort()
        yaw, steer = np.array([r[1] for r in rows]), np.array([r[2] for r in rows])
        pairs += list(zip(np.diff(yaw)[1:], np.diff(steer)[1:], np.diff(steer)[:-1], strict=True))
    d_yaw, d_label_k, d_label_before = np.array(pairs).T
    now, before = np.corrcoef(d_yaw, d_label_k)[0, 1], np.corrcoef(d_yaw, d_label_before)[0, 1]
    assert before > 0.9 and abs(now) < 0.3, (now, before)


def test_a_pulsed_frame_is_labelled_with_the_experts_decision_and_plan_not_the_pulse() -> None:
    config = HighwayConfig(episodes=1, steps=200, steering_impulse_rad=0.25)
    drive = HighwaySource(config).drives()[0]
    roll = drive.rollout()
    every = config.sim_hz // config.camera_hz
    warmup = round(config.warmup_s * config.sim_hz)
    total = warmup + config.steps * every
    pulses = steering_impulses(
        total, config.sim_hz, config.steering_impulse_rad, np.random.default_rng([drive.seed, 2])
    )
    executed = roll.trajectory.steering_rad  # ROS axes: the wheel angle the car really had
    steering = drive.read_signals().streams["steering"]
    steps = (steering.t_ns - highway.START_NS) // round(1e9 / config.sim_hz)
    pulsed = np.abs(pulses[steps]) > 0.05
    assert pulsed.sum() > 10
    label = steering.values[:, 0]
    np.testing.assert_allclose(label, roll.decisions[steps, 0])  # the expert's decision at each frame
    np.testing.assert_allclose(executed[steps[pulsed]], label[pulsed] - pulses[steps[pulsed]], atol=1e-12)
    plan = drive.read_signals().streams[EXPERT_PLAN_STREAM]
    assert np.isfinite(plan.values).all() and len(plan) == len(roll.frame_steps)


def test_the_experts_plan_points_back_to_the_lane_centre_after_a_drift() -> None:
    from highway_env.vehicle.behavior import IDMVehicle

    from karnet_data.sources.highway.expert import Decision, expert_plan

    config = HighwayConfig(start="env")
    with highway.restored_vehicle_classes():
        env = highway.make_env(config).unwrapped
        try:
            env.reset(seed=0)
            lane_index = ("a", "b", 0)
            lane = env.road.network.get_lane(lane_index)
            for offset in (-1.5, 1.5):  # highway-env's lateral axis points right
                car = IDMVehicle(
                    env.road, lane.position(20.0, offset), heading=lane.heading_at(20.0), speed=8.0
                )
                car.lane_index = car.target_lane_index = lane_index
                plan = expert_plan(env.road, car, Decision(0.0, 0.0))  # no acceleration: v h ahead
                # y is left in the plan: a car right of the centre (offset > 0) is planned to its left
                assert np.sign(plan[1]) == np.sign(offset) and abs(plan[1]) == pytest.approx(
                    abs(offset), abs=0.2
                )
                assert plan[0] > 0 and plan[2] > plan[0] and plan[4] > 0
        finally:
            env.close()
