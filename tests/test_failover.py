"""Two `magstep navigate serve` instances share walking devices. One is SIGKILLed under load and
the other carries its devices on within 2 s, from their last published state and the samples
after it fetched from the source's backfill, without a jump; or the second joins under load and
takes its share from the first's final states the same way. Each instance takes only its own
devices' samples off the bus."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest
import zenoh
from conftest import free_port, start_magstep, status_answers, stop_process, wait_until

from common import bus, messages, placement
from common.ins import kernel as K
from common.ins.filter import NavParams
from services.acquisition.emulator.fleet import FleetWalk, publish_fleet
from services.navigation.service import DeviceNavigation

pytestmark = [pytest.mark.e2e, pytest.mark.figures]

DEVICES = 4
RATE_HZ = 100.0
DURATION_S = 22.0
KILL_AT_S = 9.0
JOIN_AT_S = 6.0
HANDOVER_LIMIT_S = 2.0
WALK_SPEED_LIMIT_M_S = 2.5


def navigation_status(session: zenoh.Session, names=("nav-a", "nav-b")) -> dict[str, dict]:
    """The status of each navigation instance that answers, by instance name."""
    found = {}
    for name in names:
        for status in status_answers(session, f"magstep/status/navigation/{name}", 3.0):
            found[status.instance] = {**status.details, "counters": status.counters}
    return found


def reference_track(fleet: FleetWalk, device: int, count: int) -> dict[float, np.ndarray]:
    """The causal pose positions one filter that never stops gives each sample (mag first)."""
    navigation = DeviceNavigation.alone("ref", NavParams(), max_rate_hz=1e9, restart_gap_s=2.0)
    data = fleet.data[device]
    track = {}
    for index in range(count):
        if index % fleet.mag_every == 0:
            navigation.add_mag(messages.decode(fleet.mag_payload(device, index, 0.0, True), "mag"))
        row = navigation.add_imu(messages.decode(fleet.imu_payload(device, index, 0.0), "imu"))
        track[round(float(data.t[index]), 6)] = K.OUT.get(row[0], "position")
    return track


def check_tracks(fleet, arrivals, sent, moved, event_at):
    """Every device's poses go forward in device time, never step faster than walking speed,
    and stay within 0.3 m of one filter that never stopped; a moved device's poses come back
    within HANDOVER_LIMIT_S of ``event_at``. The hand-over time and distance are printed."""
    count = int(np.sum(np.isfinite(sent[0])))
    for device, name in enumerate(fleet.names):
        poses = sorted(((a, p) for a, p in arrivals if p.device == name), key=lambda x: x[0])
        times = np.array([p.t_device[-1] for _, p in poses])
        positions = np.array([p.position[-1] for _, p in poses])
        arrived = np.array([a for a, _ in poses])
        assert np.all(np.diff(times) > 0), f"{name}: pose times go back"
        step = np.linalg.norm(np.diff(positions[:, :2], axis=0), axis=1)
        allowed = WALK_SPEED_LIMIT_M_S * np.diff(times) + 0.05
        assert np.all(step <= allowed), f"{name}: jump of {np.max(step - allowed):.3f} m"
        reference = reference_track(fleet, device, count)
        error = [np.linalg.norm(pos[:2] - reference[round(float(t), 6)][:2])
                 for t, pos in zip(times, positions, strict=True)]  # fmt: skip
        assert max(error) < 0.3, f"{name}: {max(error):.3f} m from the uninterrupted filter"
        if name in moved:
            later = arrived[arrived > event_at]
            assert len(later), f"{name}: no pose after the hand-over"
            gap_s = np.max(np.diff(arrived[arrived > event_at - 1.0]))
            print(f"{name}: longest gap between poses around the hand-over {gap_s:.2f} s, largest "
                  f"distance from the uninterrupted filter {max(error):.3f} m")  # fmt: skip
            assert gap_s <= HANDOVER_LIMIT_S


def check_own_share(status: dict[str, dict], fleet: FleetWalk, seconds: float) -> None:
    """Each instance received at most its own devices' imu (a message per sample at most) and
    corrected fields, and none of another's."""
    for name, entry in status.items():
        counters = entry["counters"]
        assert counters.get("imu_not_owned", 0) == 0, (name, counters)
        others = fleet.devices - len(entry["devices"])
        everything = fleet.devices * RATE_HZ * seconds * (1 + 1 / fleet.mag_every)
        print(f"{name}: {len(entry['devices'])} devices, received {counters['received']} "
              f"messages of {everything:.0f} the fleet sent")  # fmt: skip
        if others:
            assert counters["received"] < everything * (len(entry["devices"]) + 0.5) / fleet.devices


def run_pair(tmp_path, event: str):
    """Two instances (nav-b started at JOIN_AT_S when ``event`` is "join") under the fleet's
    walk; with "kill", the one with more devices is SIGKILLed at KILL_AT_S. Returns the fleet,
    the pose arrivals, the send times, the devices that moved, when, the status of each
    instance before the event and after the walk."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_magstep("router", "--listen", endpoint, log_path=tmp_path / "router.log")
    common = ("navigate", "serve", "--connect", endpoint)

    def start(name):
        return start_magstep(*common, "--instance", name, log_path=tmp_path / f"{name}.log")

    nav = {"nav-a": start("nav-a")}
    if event == "kill":
        nav["nav-b"] = start("nav-b")
    fleet = FleetWalk(DEVICES, DURATION_S, RATE_HZ)
    arrivals: list[tuple[float, messages.PoseBlock]] = []
    lock = threading.Lock()

    def on_pose(sample: zenoh.Sample) -> None:
        arrived = time.time()
        pose = messages.decode(sample.payload.to_bytes(), "pose")
        with lock:
            arrivals.append((arrived, pose))

    def ready(session, names):
        status = navigation_status(session, names)
        return len(status) == len(names) and all(
            s["ready"] and len(s["instances"]) == len(names) for s in status.values()
        )

    try:
        with zenoh.open(bus.make_config(connect=[endpoint])) as session:
            session.declare_subscriber("magstep/dev/*/pose", on_pose)
            assert wait_until(lambda: ready(session, tuple(nav)), 120, 0.5), (
                tmp_path / "nav-a.log"
            ).read_text()
            stop = threading.Event()
            sent: list[np.ndarray] = []
            publisher = threading.Thread(
                target=lambda: sent.append(
                    publish_fleet(session, fleet, "magstep", corrected_mag=True, stop=stop.is_set)
                ),
                daemon=True,
            )
            publisher.start()
            time.sleep(KILL_AT_S if event == "kill" else JOIN_AT_S)
            before = navigation_status(session, tuple(nav))
            owned = {name: set(s["devices"]) for name, s in before.items()}
            assert set().union(*owned.values()) == set(fleet.names), owned
            if event == "kill":
                assert not set.intersection(*owned.values()), owned
                victim = max(owned, key=lambda name: len(owned[name]))
                moved = owned[victim]
                os.killpg(nav[victim].pid, signal.SIGKILL)
                event_at = time.time()
                nav[victim].wait(10)
            else:
                event_at = time.time()
                nav["nav-b"] = start("nav-b")
                moved = {d for d in fleet.names if placement.owner(d, nav) == "nav-b"}
            publisher.join(DURATION_S + 30)
            assert sent, "the publisher did not finish"
            time.sleep(1.0)
            after = navigation_status(session, tuple(nav))
    finally:
        for process in (*nav.values(), router):
            stop_process(process)
    return fleet, arrivals, sent[0], moved, event_at, before, after


def test_killed_instance_hands_its_devices_over_without_a_jump(tmp_path):
    fleet, arrivals, sent, moved, killed_at, before, after = run_pair(tmp_path, "kill")
    assert moved
    check_own_share(before, fleet, KILL_AT_S)
    (survivor,) = after
    survivor_status = after[survivor]
    assert set(survivor_status["devices"]) == set(fleet.names)
    counters = survivor_status["counters"]
    assert counters["handovers"] >= len(moved)
    # the samples between each moved device's last state and the first that came live
    assert counters["backfilled_samples"] >= len(moved)
    check_tracks(fleet, arrivals, sent, moved, killed_at)


def test_a_joining_instance_takes_its_share_from_final_states_without_a_jump(tmp_path):
    fleet, arrivals, sent, moved, joined_at, before, after = run_pair(tmp_path, "join")
    assert moved, "with these names nav-b owns some of the devices"
    assert set(before["nav-a"]["devices"]) == set(fleet.names)
    assert {name: set(s["devices"]) for name, s in after.items()} == {
        "nav-a": set(fleet.names) - moved,
        "nav-b": moved,
    }
    assert after["nav-b"]["counters"]["handovers"] == len(moved)
    assert after["nav-a"]["counters"]["devices_given"] == len(moved)
    # nav-a took every device until nav-b came: only nav-b's share is its own throughout
    check_own_share({"nav-b": after["nav-b"]}, fleet, DURATION_S)
    check_tracks(fleet, arrivals, sent, moved, joined_at)
