"""Many pedestrians at once: N simulated foot-mounted MTis, each walking its own rectangle, put
on the bus as acquisition would (one imu sample per message, mag/raw every ``mag_every``-th;
the samples a late publisher finds due at once go as one block, as acquisition sends what one
serial read gave it).

The samples are computed ahead (common.sim), so publishing costs only the packing and the put;
the send time of every sample is kept, so a receiver can measure the latency of what it gets.
Used by the scale benchmark and the fail-over test; `magstep up --devices N` runs real emulated
MTis on pseudo-terminals instead.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import msgpack
import numpy as np

from common import backfill, keys, messages
from common.imu_payload import ImuEncoder
from common.limits import CATCH_UP_S, DEFAULT_LIMITS
from common.sim.scenarios import walk_rectangle
from common.sim.sensors import ImuModel, MagnetometerModel, SensorData, simulate

FLEET_FIRST_ID = 0x0A000000


def device_names(count: int) -> list[str]:
    """The names of the fleet's devices: DeviceIDs in hex, as an MTi would be named."""
    return [f"{FLEET_FIRST_ID + k:08X}" for k in range(count)]


@dataclass
class FleetWalk:
    """``devices`` walks of ``duration_s`` at ``rate_hz``: device k walks a rectangle of its own
    size and heading, with its own sensor noise (seed k)."""

    devices: int
    duration_s: float = 20.0
    rate_hz: float = 400.0
    mag_every: int = 4
    names: list[str] = field(init=False)
    data: list[SensorData] = field(init=False)

    def __post_init__(self) -> None:
        if self.devices < 1 or self.duration_s <= 0 or self.rate_hz <= 0 or self.mag_every < 1:
            raise ValueError("devices, duration_s, rate_hz and mag_every must be positive")
        self.names = device_names(self.devices)
        self.data = []
        imu = ImuModel.mti_g710()
        magnetometer = MagnetometerModel(noise_ut=0.3)
        for k in range(self.devices):
            laps = 1
            while True:
                truth = walk_rectangle(
                    4.0 + (k % 5), 3.0 + (k % 3), laps=laps, rate_hz=self.rate_hz,
                    initial_heading_deg=(37.0 * k) % 360.0,
                )  # fmt: skip
                if truth.t[-1] >= self.duration_s or laps >= 20:
                    break
                laps += 1
            data = simulate(truth, imu, magnetometer, seed=k)
            self.data.append(data)
        self.samples = min(int(self.duration_s * self.rate_hz), min(len(d.t) for d in self.data))
        self._encoders = [ImuEncoder(name) for name in self.names]

    def imu_payload(self, device: int, index: int, t_host: float, samples: int = 1) -> bytes:
        """The imu message of the ``samples`` samples up to ``index`` (msgpack of the wire
        contract, packed directly; one sample as acquisition packs it, common.imu_payload), all
        received at ``t_host``."""
        data = self.data[device]
        if samples == 1:
            return self._encoders[device].encode(
                float(data.t[index]), index, t_host, data.acc[index].tolist(),
                data.gyr[index].tolist(),
            )  # fmt: skip
        rows = slice(index - samples + 1, index + 1)
        return msgpack.packb(
            {
                "v": messages.SCHEMA_VERSION,
                "type": "imu",
                "device": self.names[device],
                "t_device": data.t[rows].tolist(),
                "counter": list(range(rows.start, rows.stop)),
                "t_host": [t_host] * samples,
                "acc": data.acc[rows].tolist(),
                "gyr": data.gyr[rows].tolist(),
                "n": samples,
            }  # fmt: skip
        )

    def mag_payload(self, device: int, index: int, t_host: float, corrected: bool) -> bytes:
        """The mag/raw (device units) or mag/corrected (µT) message of one sample."""
        data = self.data[device]
        field_ = data.mag[index] if corrected else data.mag[index] / 50.0
        payload = {
            "v": messages.SCHEMA_VERSION, "type": "mag", "device": self.names[device],
            "t_device": [float(data.t[index])], "counter": [index], "t_host": [t_host],
            "magnetic_field": [field_.tolist()], "unit": "uT" if corrected else "normalised",
            "n": 1,
        }  # fmt: skip
        if corrected:
            payload["calibration_version"] = 0
        return msgpack.packb(payload)


def publish_fleet(
    session,
    fleet: FleetWalk,
    namespace: str,
    *,
    corrected_mag: bool = False,
    stop: Callable[[], bool] = lambda: False,
    samples: int | None = None,
    block: int = 1,
) -> np.ndarray:
    """Put the fleet's samples on the bus in real time (each tick every device's sample, then
    the magnetometer every ``mag_every``-th), with BLOCK congestion control as acquisition does;
    with ``block`` > 1 the imu samples go as blocks of that many, each put when its last sample
    is due (acquisition's ``--block``). A publisher that wakes late puts every device's
    samples due by then as one block (at most CATCH_UP_S of them, or ``block``), as
    acquisition publishes all that one read of its serial port returned: the backlog of a
    stall goes in fewer messages, and nothing waits for a sample not due yet. Like
    acquisition, each device's imu stream has its presence token and its backfill queryable
    (``{key}/backfill``, answered with the payloads sent so far, as they were sent). Returns
    the send time (Unix s) of each device's imu samples, (devices, samples), NaN for those not
    sent."""
    from common.bus import declare_presence, declare_publisher

    count = min(samples or fleet.samples, fleet.samples)
    mag_stream = "mag/corrected" if corrected_mag else "mag/raw"
    imu_keys = [keys.imu(namespace, n) for n in fleet.names]
    imu_pubs = [declare_publisher(session, key) for key in imu_keys]
    mag_pubs = [
        declare_publisher(session, keys.device_key(namespace, n, mag_stream)) for n in fleet.names
    ]
    sent = np.full((fleet.devices, count), np.nan)
    starts = np.full(count, -1, dtype=np.int64)
    mag_put = np.full(fleet.devices, -1, dtype=np.int64)
    backfill_queryable = session.declare_queryable(
        backfill.backfill_key(keys.all_devices(namespace, "imu")),
        lambda query: _answer_backfill(query, fleet, namespace, sent, starts),
    )
    mag_backfill_queryable = session.declare_queryable(
        backfill.backfill_key(keys.all_devices(namespace, mag_stream)),
        lambda query: _answer_mag_backfill(query, fleet, namespace, sent, mag_put, corrected_mag),
    )
    presence = [declare_presence(session, key) for key in imu_keys]
    period = 1.0 / fleet.rate_hz
    most = max(block, min(DEFAULT_LIMITS.max_block["imu"], int(fleet.rate_hz * CATCH_UP_S)))
    start = time.monotonic()
    first = 0
    try:
        while first < count:
            due = start + (first + block - 1) * period
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if stop():
                break
            late = int((time.monotonic() - start) / period)
            last = min(count - 1, first + most - 1, max(first + block - 1, late))
            starts[last] = first
            for device in range(fleet.devices):
                now = time.time()
                imu_pubs[device].put(fleet.imu_payload(device, last, now, last - first + 1))
                sent[device, first : last + 1] = now
                for index in range(first + (-first) % fleet.mag_every, last + 1, fleet.mag_every):
                    mag_pubs[device].put(fleet.mag_payload(device, index, now, corrected_mag))
                    mag_put[device] = index
            first = last + 1
    finally:
        for entity in [*presence, backfill_queryable, mag_backfill_queryable, *imu_pubs,
                       *mag_pubs]:  # fmt: skip
            entity.undeclare()
    return sent


def _fleet_device(query, fleet: FleetWalk, namespace: str) -> int | None:
    """The fleet index of the device whose backfill ``query`` asks for; None, with an error
    reply, for a device not in the fleet."""
    stream_key = backfill.stream_of_backfill(str(query.key_expr)) or ""
    parsed = keys.parse_device_key(namespace, stream_key)
    if parsed is None or parsed[0] not in fleet.names:
        query.reply_err(f"no such device in the fleet: {stream_key}".encode())
        return None
    return fleet.names.index(parsed[0])


def _answer_mag_backfill(
    query,
    fleet: FleetWalk,
    namespace: str,
    sent: np.ndarray,
    mag_put: np.ndarray,
    corrected: bool,
) -> None:
    """Answer a magnetometer stream's ``{key}/backfill?from=A;to=B`` with its one-sample
    payloads already put (``mag_put``: the last sample index put per device) whose counters
    meet [A, B], each as it was sent; an error reply for a bad range or a device not in the
    fleet."""
    from common.bus import reply_backfill

    with query:
        device = _fleet_device(query, fleet, namespace)
        if device is None:
            return

        def between(first: int, last: int) -> Iterator[bytes]:
            first, last = max(first, 0), min(last, int(mag_put[device]))
            for index in range(first + (-first) % fleet.mag_every, last + 1, fleet.mag_every):
                yield fleet.mag_payload(device, index, float(sent[device, index]), corrected)

        reply_backfill(query, between)


def _answer_backfill(
    query, fleet: FleetWalk, namespace: str, sent: np.ndarray, starts: np.ndarray
) -> None:
    """Answer ``{key}/backfill?from=A;to=B`` with the imu payloads already sent whose counters
    (the sample indices) meet [A, B], each as it was sent (``starts[i]``: the first sample of
    the block that ended at sample i, -1 where none ended); an error reply for a bad range or
    a device not in the fleet."""
    from common.bus import reply_backfill

    with query:
        device = _fleet_device(query, fleet, namespace)
        if device is None:
            return
        times = sent[device]

        def between(first: int, last: int) -> Iterator[bytes]:
            first, last = max(first, 0), min(last, len(times) - 1)
            for end in np.flatnonzero(starts[first:] >= 0) + first:
                begin = int(starts[end])
                if begin > last or not np.isfinite(times[end]):
                    return
                yield fleet.imu_payload(device, int(end), float(times[end]), int(end) - begin + 1)

        reply_backfill(query, between)
