"""The error-state EKF one sample at a time: the only implementation, offline and online
(`stages.observe` feeds it, a recorded drive in event order or a car sample by sample).

Feed samples in time order; at equal stamps IMU first, then GNSS, then speed, then any `state_at`
(the order `stages.observe.run_ekf` uses). Before the start (see `initialise`) IMU samples and fixes are buffered
and speed reports ignored; at the first fix that makes `start_at` succeed the filter starts there,
and every later sample

- IMU: propagates from the previous event with the held sample over the real dt (int ns
  differences), then holds the new sample (with attitude="imu_orientation", also its orientation);
- GNSS: propagates, then applies the position update;
- speed: propagates, then applies the speed update (only when `config.speed_sigma_mps` is set).

`state_at(t_ns, ahead_s)` only observes: the state propagated to t_ns with the held sample, and that
state propagated `ahead_s` further (the "predicted" state). It never changes the filter.
"""

from __future__ import annotations

import math

import numpy as np

from karnet_data.records import IMU_COLUMNS, IMU_ORIENTATION_COLUMNS, FloatArray, Stream
from karnet_data.stages import geo
from karnet_data.stages.ekf.config import NS_PER_S, EkfConfig
from karnet_data.stages.ekf.filter import predict, propagate, replace_attitude, update, update_speed
from karnet_data.stages.ekf.initial import gnss_covariance, imu_quaternions, start_at

OUTPUT_INDEX = [0, 1, 3, 4]  # [east_m, north_m, v_east_mps, v_north_mps] of the nominal state


class OnlineEkf:
    """The filter's state between samples. `origin_lla`: the ENU origin (default: the first fix)."""

    def __init__(self, config: EkfConfig, origin_lla: tuple[float, float, float] | None = None) -> None:
        self.config = config
        self.origin_lla = origin_lla
        self.residuals: list[float] = []  # horizontal, posterior, at each update fix
        self.start_ns: int | None = None
        self._imu_t: list[int] = []  # buffered until the start
        self._imu_f: list[FloatArray] = []
        self._imu_w: list[FloatArray] = []
        self._imu_q: list[FloatArray | None] = []
        self._fix_t: list[int] = []
        self._fixes: list[FloatArray] = []
        self._x = np.zeros(0)
        self._P = np.zeros((0, 0))
        self._V = gnss_covariance(config)
        self._t_state = 0
        self._f = np.zeros(3)
        self._w = np.zeros(3)

    @property
    def started(self) -> bool:
        return self.start_ns is not None

    # --- raw samples (what a car or the simulator gives) ------------------------------------------

    def imu(self, t_ns: int, values: FloatArray) -> None:
        """One IMU sample in the IMU stream's columns (IMU_COLUMNS, then IMU_ORIENTATION_COLUMNS
        for attitude="imu_orientation")."""
        q = None
        if self.config.attitude == "imu_orientation":
            columns = IMU_COLUMNS + IMU_ORIENTATION_COLUMNS
            row = Stream("imu", np.array([t_ns], np.int64), np.asarray(values)[None, :10], columns)
            q = imu_quaternions(row, self.config)[0]
        self.imu_sample(t_ns, np.asarray(values)[0:3], np.asarray(values)[3:6], q)

    def gnss(self, t_ns: int, lla: tuple[float, float, float]) -> None:
        """One fix: latitude deg, longitude deg, altitude m."""
        if self.origin_lla is None:
            self.origin_lla = (float(lla[0]), float(lla[1]), float(lla[2]))
        enu = geo.geodetic_to_enu(np.array([lla[0]]), np.array([lla[1]]), np.array([lla[2]]), self.origin_lla)
        self.gnss_enu(t_ns, enu[0])

    # --- prepared samples (stages.observe converts whole streams at once) --------------------------------

    def imu_sample(self, t_ns: int, f_body: FloatArray, w_body: FloatArray, q: FloatArray | None) -> None:
        """An IMU sample: specific force, angular rate (unused with an orientation q), orientation."""
        w = np.zeros(3) if q is not None else w_body  # imu_orientation: the attitude comes from q
        if not self.started:
            self._imu_t.append(t_ns)
            self._imu_f.append(f_body)
            self._imu_w.append(w)
            self._imu_q.append(q)
            return
        self._advance(t_ns)
        self._f, self._w = f_body, w
        if q is not None:
            self._x, self._P = replace_attitude(self._x, self._P, q, self.config.orientation_sigma_rad)

    def gnss_enu(self, t_ns: int, z_enu_m: FloatArray) -> None:
        """A fix already in ENU metres around `origin_lla`."""
        if not self.started:
            self._fix_t.append(t_ns)
            self._fixes.append(z_enu_m)
            self._try_start()
            return
        self._advance(t_ns)
        self._x, self._P = update(self._x, self._P, z_enu_m, self._V)
        self.residuals.append(math.hypot(z_enu_m[0] - self._x[0], z_enu_m[1] - self._x[1]))

    def speed(self, t_ns: int, speed_mps: float) -> None:
        """A speed report (CAN); ignored before the start and without `config.speed_sigma_mps`."""
        # A report at the start stamp comes after the initialising fix: the start already holds it.
        if self.start_ns is None or t_ns <= self.start_ns or self.config.speed_sigma_mps is None:
            return
        self._advance(t_ns)
        self._x, self._P = update_speed(self._x, self._P, speed_mps, float(self.config.speed_sigma_mps))

    def state_at(self, t_ns: int, ahead_s: float = 0.0) -> tuple[FloatArray, FloatArray] | None:
        """(corrected, predicted) [east_m, north_m, v_east_mps, v_north_mps] at t_ns, or None before
        the start or for a stamp before it."""
        if self.start_ns is None or t_ns < self.start_ns:
            return None
        x = (
            propagate(self._x, self._f, self._w, (t_ns - self._t_state) / NS_PER_S)
            if t_ns > self._t_state
            else self._x
        )
        return x[OUTPUT_INDEX], propagate(x, self._f, self._w, ahead_s)[OUTPUT_INDEX]

    def attitude_yaw_rad(self) -> float | None:
        """The yaw of the filter's orientation (counter-clockwise from east), or None before the start."""
        if self.start_ns is None:
            return None
        w, x, y, z = (float(c) for c in self._x[6:10])
        return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))

    # --- internals --------------------------------------------------------------------------------

    def _advance(self, t_ns: int) -> None:
        if t_ns > self._t_state:
            c = self.config
            dt_s = (t_ns - self._t_state) / NS_PER_S
            self._x, self._P = predict(
                self._x, self._P, self._f, self._w, dt_s, c.accel_noise_mps2, c.gyro_noise_radps
            )
            self._t_state = t_ns

    def _try_start(self) -> None:
        if not self._imu_t:
            return
        imu_t = np.asarray(self._imu_t, np.int64)
        fix_t = np.asarray(self._fix_t, np.int64)
        q = self._imu_q
        imu_q = np.asarray(q) if q[0] is not None else None
        init = start_at(len(fix_t) - 1, imu_t, imu_q, fix_t, np.asarray(self._fixes), self.config)
        if init is None:
            return
        self.start_ns = self._t_state = int(fix_t[init.fix_index])
        self._x, self._P = init.x, init.P
        held = len(imu_t) - 1  # samples arrive in time order: the last buffered one is held
        self._f, self._w = self._imu_f[held], self._imu_w[held]
        self._imu_t, self._imu_f, self._imu_w, self._imu_q, self._fix_t, self._fixes = [], [], [], [], [], []
