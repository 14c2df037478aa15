import pytest

from common import keys


def test_device_keys_follow_the_contract():
    assert keys.imu("magstep", "0x0380AB12") == "magstep/dev/0x0380AB12/imu"
    assert keys.mag_raw("ns", "d1") == "ns/dev/d1/mag/raw"
    assert keys.mag_corrected("ns", "d1") == "ns/dev/d1/mag/corrected"
    assert keys.pose("ns", "d1") == "ns/dev/d1/pose"
    assert keys.calibration("ns", "d1") == "ns/dev/d1/calibration"
    assert keys.calibration_session("ns", "d1") == "ns/dev/d1/calibration/session"
    assert keys.alive("ns", "navigation", "host-12") == "ns/alive/navigation/host-12"
    assert keys.all_devices("ns", "mag/raw") == "ns/dev/*/mag/raw"


@pytest.mark.parametrize(
    ("name", "reason"),
    [
        ("a/b", "slash"),
        ("dev*", "wildcard"),
        ("$dev", "dollar"),
        ("my dev", "white space"),
        ("tab\tdev", "white space"),
        ("", "non-empty"),
        ("dev?x", "question mark"),
        ("dév", "may only contain"),
    ],
)
def test_bad_device_names_are_refused_with_the_reason(name, reason):
    with pytest.raises(keys.KeyNameError, match=reason):
        keys.imu("magstep", name)


def test_bad_namespace_is_refused():
    with pytest.raises(keys.KeyNameError, match="namespace"):
        keys.pose("a/b", "dev")


def test_unknown_stream_is_refused():
    with pytest.raises(keys.KeyNameError, match="unknown stream"):
        keys.all_devices("ns", "temperature")


def test_parse_keys_back():
    assert keys.parse_device_key("ns", "ns/dev/d1/mag/raw") == ("d1", "mag/raw")
    assert keys.parse_device_key("ns", "ns/dev/d1/imu") == ("d1", "imu")
    assert keys.parse_device_key("ns", "other/dev/d1/imu") is None
    assert keys.parse_device_key("ns", "ns/dev/d1/unknown") is None
    assert keys.parse_alive_key("ns", "ns/alive/calibration/h-1") == ("calibration", "h-1")
    assert keys.parse_alive_key("ns", "ns/alive/calibration") is None
