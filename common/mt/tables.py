"""Tables of the MT protocol: message identifiers, error codes, baud rate codes.

From the Xsens MT Low Level Communication Protocol document (message reference, Error message,
SetBaudrate). One table each, used by both the encoders and the decoders.
"""

from __future__ import annotations

MESSAGE_IDS: dict[str, int] = {
    "ReqDID": 0x00,
    "DeviceID": 0x01,
    "InitMT": 0x02,
    "InitMTResults": 0x03,
    "ReqConfiguration": 0x0C,
    "Configuration": 0x0D,
    "RestoreFactoryDef": 0x0E,
    "RestoreFactoryDefAck": 0x0F,
    "GoToMeasurement": 0x10,
    "GoToMeasurementAck": 0x11,
    "ReqFWRev": 0x12,
    "FirmwareRev": 0x13,
    "ReqBaudrate": 0x18,
    "ReqBaudrateAck": 0x19,
    "ReqProductCode": 0x1C,
    "ProductCode": 0x1D,
    "ReqHardwareVersion": 0x1E,
    "HardwareVersion": 0x1F,
    "RunSelfTest": 0x24,
    "SelfTestResults": 0x25,
    "GoToConfig": 0x30,
    "GoToConfigAck": 0x31,
    "MTData": 0x32,
    "ReqData": 0x34,
    "MTData2": 0x36,
    "WakeUp": 0x3E,
    "WakeUpAck": 0x3F,
    "Reset": 0x40,
    "ResetAck": 0x41,
    "Error": 0x42,
    "Warning": 0x43,
    "ReqOptionFlags": 0x48,
    "ReqOptionFlagsAck": 0x49,
    "ReqUTCTime": 0x60,
    "UTCTime": 0x61,
    "ReqAvailableFilterProfiles": 0x62,
    "AvailableFilterProfiles": 0x63,
    "ReqFilterProfile": 0x64,
    "ReqFilterProfileAck": 0x65,
    "ReqLocationID": 0x84,
    "ReqLocationIDAck": 0x85,
    "ReqStringOutputType": 0x8E,
    "ReqStringOutputTypeAck": 0x8F,
    "ReqOutputConfiguration": 0xC0,
    "ReqOutputConfigurationAck": 0xC1,
}
"""Message name -> MID. Set* messages share the MID of their Req* form (payload decides)."""

MESSAGE_NAMES: dict[int, str] = {mid: name for name, mid in MESSAGE_IDS.items()}

SET_ALIASES: dict[str, str] = {
    "SetBaudrate": "ReqBaudrate",
    "SetBaudrateAck": "ReqBaudrateAck",
    "SetOutputConfiguration": "ReqOutputConfiguration",
    "SetOutputConfigurationAck": "ReqOutputConfigurationAck",
    "OutputConfiguration": "ReqOutputConfigurationAck",
    "SetOptionFlags": "ReqOptionFlags",
    "SetLocationID": "ReqLocationID",
    "SetFilterProfile": "ReqFilterProfile",
    "SetStringOutputType": "ReqStringOutputType",
}


def mid(name: str) -> int:
    """MID of a message name (``GoToConfig``, ``SetOutputConfiguration`` ...)."""
    return MESSAGE_IDS[SET_ALIASES.get(name, name)]


def ack_of(request_mid: int) -> int:
    """MID of the acknowledgement of a request: the request MID plus one."""
    return (request_mid + 1) & 0xFF


ERROR_CODES: dict[int, str] = {
    3: "period sent is not within the valid range",
    4: "message sent is invalid",
    30: "timer overflow: the sampling period is too short",
    32: "requested baud rate is not in the valid range",
    33: "a parameter is invalid or not within range",
    40: "device error: try updating the firmware",
    41: "data overflow: the device produces more data than the baud rate allows",
    42: "buffer overflow: the sample buffer filled during a communication outage",
}
"""Error (0x42) code -> meaning."""


BAUD_CODES: dict[int, int] = {
    4800: 0x0B,
    9600: 0x09,
    14400: 0x08,
    19200: 0x07,
    28800: 0x06,
    38400: 0x05,
    57600: 0x04,
    76800: 0x03,
    115200: 0x02,
    230400: 0x01,
    460800: 0x00,
    921600: 0x0A,
}
"""Baud rate in bit/s -> the one-byte code of SetBaudrate."""

BAUD_RATES: dict[int, int] = {code: rate for rate, code in BAUD_CODES.items()}
BAUD_RATES[0x80] = 921600

DEFAULT_BAUD = 115200
BAUD_SEARCH_ORDER = (115200, 921600, 460800, 230400, 57600, 38400, 19200, 9600)
"""Rates tried, in order, when the device does not answer at the configured one."""


class MTDeviceError(Exception):
    """The device answered with an Error (0x42) message."""

    def __init__(self, code: int, extra: bytes = b"") -> None:
        self.code = code
        self.extra = extra
        meaning = ERROR_CODES.get(code, "unknown error code")
        super().__init__(f"MT device error {code} (0x{code:02X}): {meaning}")


def decode_error(payload: bytes) -> MTDeviceError:
    """The exception for an Error message payload (first byte: error code)."""
    if not payload:
        return MTDeviceError(-1)
    return MTDeviceError(payload[0], bytes(payload[1:]))


def encode_error(code: int) -> bytes:
    """Payload of an Error message with ``code``."""
    return bytes((code & 0xFF,))
