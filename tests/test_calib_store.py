"""The calibration store on real SQLite files: versions, activation, export/import, SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys

import numpy as np
import pytest
from conftest import PROJECT_ROOT, run_magstep

from common.calibration import Calibration, calibrate, given_field
from services.calibration.store import CalibrationStore, StoreError


def a_fit(seed: int = 0, field: float = 50.0) -> Calibration:
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(400, 3))
    u /= np.linalg.norm(u, axis=1)[:, None]
    return calibrate(u * field * 0.9 + rng.uniform(-20, 20, 3), field=given_field(field))


def test_versions_increase_per_device_and_one_is_active(tmp_path):
    with CalibrationStore(tmp_path / "c.sqlite") as store:
        v1 = store.add("dev1", a_fit(1), "test")
        v2 = store.add("dev1", a_fit(2), "test")
        other = store.add("dev2", a_fit(3), "test")
        assert (v1.version, v2.version, other.version) == (1, 2, 1)
        assert store.active("dev1").version == 2
        assert [f.version for f in store.history("dev1")] == [2, 1]
        assert [f.active for f in store.history("dev1")] == [True, False]
        inactive = store.add("dev1", a_fit(4), "test", activate=False)
        assert inactive.version == 3 and store.active("dev1").version == 2
        store.activate("dev1", 1)
        assert store.active("dev1").version == 1
        with pytest.raises(StoreError, match="no fit version 9"):
            store.activate("dev1", 9)
        assert store.active("dev1").version == 1
        assert store.get("dev1", 7) is None and store.active("nobody") is None
        assert store.devices() == ["dev1", "dev2"]
    with CalibrationStore(tmp_path / "c.sqlite") as again:
        fit = again.get("dev1", 2)
        np.testing.assert_allclose(fit.calibration.hard_iron, v2.calibration.hard_iron)
        assert fit.calibration.quality == json.loads(json.dumps(v2.calibration.quality))
        assert again.integrity() == "ok"


def test_wire_record_of_a_stored_fit(tmp_path):
    from common import messages

    with CalibrationStore(tmp_path / "c.sqlite") as store:
        fit = store.add("dev1", a_fit(5), "test")
        record = messages.decode(messages.encode(fit.to_record()), "calibration")
        assert record.version == 1 and record.active and record.device == "dev1"
        np.testing.assert_allclose(record.hard_iron, fit.calibration.hard_iron)


def test_export_import_round_trip(tmp_path):
    with CalibrationStore(tmp_path / "a.sqlite") as a:
        a.add("dev1", a_fit(6), "s1")
        a.add("dev1", a_fit(7), "s2")
        a.activate("dev1", 1)
        exported = a.export("dev1")
    assert [e["version"] for e in exported] == [1, 2]
    text = json.dumps(exported)
    with CalibrationStore(tmp_path / "b.sqlite") as b:
        b.add("devX", a_fit(8), "local")
        stored = b.import_fits(json.loads(text), device="devX", activate=True)
        assert [s.version for s in stored] == [2, 3]
        assert b.active("devX").version == 2  # the one active in the export
        np.testing.assert_allclose(b.get("devX", 3).calibration.soft_iron, exported[1]["soft_iron"])
        assert "imported version 2" in b.get("devX", 3).source


@pytest.mark.parametrize(
    "payload, message",
    [
        ([], "non-empty JSON list"),
        ({"a": 1}, "non-empty JSON list"),
        ([1], "entry 0: expected an object"),
        ([{"hard_iron": [1, 2]}], "entry 0"),
    ],
)
def test_import_refuses_malformed_and_stores_nothing(tmp_path, payload, message):
    with CalibrationStore(tmp_path / "c.sqlite") as store:
        good = store.export() or [
            {**a_fit(9).as_dict(), "device": "dev1", "version": 1, "source": "x"}
        ]
        with pytest.raises(ValueError, match=message):
            store.import_fits(payload)
        with pytest.raises(ValueError, match="entry 1"):
            store.import_fits([*good, {"soft_iron": "x"}])
        assert store.devices() == []


def test_not_a_store(tmp_path):
    path = tmp_path / "junk.sqlite"
    path.write_bytes(b"this is not a database at all" * 200)
    with pytest.raises(StoreError, match="not a usable calibration store"):
        CalibrationStore(path)


def test_newer_schema_is_refused(tmp_path):
    path = tmp_path / "new.sqlite"
    db = sqlite3.connect(path)
    db.execute("PRAGMA user_version=99")
    db.close()
    with pytest.raises(StoreError, match="newer"):
        CalibrationStore(path)


WRITER = """
import sys, numpy as np
from common.calibration import calibrate, given_field
from services.calibration.store import CalibrationStore
rng = np.random.default_rng(0)
u = rng.normal(size=(300, 3)); u /= np.linalg.norm(u, axis=1)[:, None]
cal = calibrate(u * 45 + 3, field=given_field(50))
store = CalibrationStore(sys.argv[1])
while True:
    fit = store.add("dev1", cal, "loop")
    print(fit.version, flush=True)
"""


def test_sigkill_while_writing_leaves_every_committed_fit(tmp_path):
    path = tmp_path / "killed.sqlite"
    child = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path)],
        cwd=PROJECT_ROOT,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONPATH": str(PROJECT_ROOT)},
    )
    committed = []
    try:
        for line in child.stdout:
            committed.append(int(line))
            if len(committed) >= 40:
                break
    finally:
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
    assert child.returncode == -signal.SIGKILL
    assert committed == list(range(1, 41))
    with CalibrationStore(path) as store:
        assert store.integrity() == "ok"
        versions = [f.version for f in store.history("dev1")]
        assert versions[-40:] == list(range(40, 0, -1))
        assert versions == list(range(len(versions), 0, -1))  # no gap, nothing half-written
        assert len([f for f in store.history("dev1") if f.active]) == 1
        assert store.active("dev1").version == versions[0]
        store.add("dev1", store.active("dev1").calibration, "after")
        assert store.active("dev1").version == versions[0] + 1


def test_import_and_export_files_on_the_command_line(tmp_path):
    store = str(tmp_path / "c.sqlite")
    absent = run_magstep(
        "calib", "import", str(tmp_path / "absent.json"), "--dev", "d1", "--store", store
    )
    assert absent.returncode != 0 and "absent.json" in absent.stderr
    broken = tmp_path / "broken.json"
    broken.write_text('[{"hard_iron": ')
    malformed = run_magstep("calib", "import", str(broken), "--dev", "d1", "--store", store)
    assert malformed.returncode != 0 and "broken.json is not JSON" in malformed.stderr
    assert "Expecting value" in malformed.stderr
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"this is not a database at all" * 200)
    unusable = run_magstep("calib", "export", "--dev", "d1", "--store", str(junk))
    assert unusable.returncode != 0 and "not a usable calibration store" in unusable.stderr
    good = tmp_path / "good.json"
    good.write_text(json.dumps([{**a_fit(10).as_dict(), "device": "x", "version": 4}]))
    imported = run_magstep("calib", "import", str(good), "--dev", "d1", "--store", store)
    assert imported.returncode == 0, imported.stderr
    exported = run_magstep("calib", "export", "--dev", "d1", "--store", store)
    assert exported.returncode == 0, exported.stderr
    assert [fit["version"] for fit in json.loads(exported.stdout)] == [1]
