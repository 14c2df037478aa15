"""What a plain zenoh client sees: payloads declare their encoding, and a wildcard query on the
calibration key answers once per matching device."""

from __future__ import annotations

import numpy as np
import pytest
import zenoh
from conftest import free_port, start_magstep, stop_process, wait_until

from common import bus, keys, messages
from common.calibration import Calibration
from common.calibration.field import given_field
from services.calibration.store import CalibrationStore
from services.runtime import Service

pytestmark = pytest.mark.e2e


def fit(scale: float) -> Calibration:
    return Calibration(
        hard_iron=np.array([0.1, -0.2, 0.05]),
        soft_iron=np.eye(3) * scale,
        field=given_field(50.0),
        method="paper",
        quality={},
    )


def test_wildcard_calibration_query_answers_per_device(tmp_path, router_endpoint):
    store_path = tmp_path / "cal.sqlite"
    with CalibrationStore(store_path) as store:
        store.add("footL", fit(50.0), "test")
        store.add("footR", fit(51.0), "test")
        store.add("footR", fit(52.0), "test")
        store.add("spare", fit(53.0), "test", activate=False)
    service = start_magstep(
        "calib", "serve", "--store", str(store_path), "--connect", router_endpoint,
        "--listen", f"tcp/127.0.0.1:{free_port()}", log_path=tmp_path / "calib.log",
    )  # fmt: skip
    conf = bus.make_config(mode="client", listen=[], connect=[router_endpoint])
    try:
        with zenoh.open(conf) as session:

            def replies(selector: str) -> list:
                none = zenoh.ConsolidationMode.NONE
                answers = list(session.get(selector, timeout=5.0, consolidation=none))
                return [r.ok for r in answers if r.ok is not None]

            active = wait_until(lambda: replies("magstep/dev/*/calibration"), 60, 0.5)
            assert sorted(str(r.key_expr) for r in active) == [
                "magstep/dev/footL/calibration",
                "magstep/dev/footR/calibration",
            ], (tmp_path / "calib.log").read_text()
            records = {str(r.key_expr): messages.decode(r.payload.to_bytes()) for r in active}
            assert records["magstep/dev/footR/calibration"].version == 2
            assert all(str(r.encoding) == messages.ENCODING for r in active)
            history = replies("magstep/dev/foot$*/calibration?history")
            assert len(history) == 3
            one = replies("magstep/dev/spare/calibration?version=1")
            assert len(one) == 1 and messages.decode(one[0].payload.to_bytes()).device == "spare"
    finally:
        stop_process(service)


def test_published_samples_declare_msgpack_with_the_schema_version(router_endpoint):
    got = []
    conf = bus.make_config(mode="peer", listen=[], connect=[router_endpoint])
    with zenoh.open(conf) as listener:
        listener.declare_subscriber("t/dev/d/imu", got.append)
        service = Service("probe", bus.BusSettings(namespace="t", connect=(router_endpoint,)))
        with service:
            publisher = service.publisher(keys.imu("t", "d"))
            assert wait_until(lambda: publisher.zenoh_publisher.matching_status.matching, 20)
            t = np.array([0.0])
            block = messages.ImuBlock("d", t, np.array([0]), t, np.zeros((1, 3)), np.zeros((1, 3)))
            publisher.put(block)
            assert wait_until(lambda: got, 10)
    assert str(got[0].encoding) == messages.ENCODING == "application/msgpack;magstep-v1"
